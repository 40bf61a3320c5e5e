//! Snapshot and resume of the beam navigator (a restarted navfilter process continues from
//! its predecessor's state instead of realigning).

use ldvnav_nav::attitude::{Euler, quat_from_array};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf_beam::{BeamFilter, NB};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::NavState;
use nalgebra::Vector3;

use super::{BeamNavigator, Running, beam_config};
use crate::frontend::Frontend;
use crate::gap::GapBridge;
use crate::navigator::StartError;

impl BeamNavigator {
    /// The state to resume from after a restart: navigation state, the 18-state covariance,
    /// biases, the LDV calibration and the dead-reckoned position. Fault-exclusion state is
    /// not kept: a resumed filter judges both beams afresh.
    pub fn snapshot(&self) -> Option<crate::Snapshot> {
        let r = self.run.as_deref()?;
        let m = r.filter.mounting();
        Some(crate::Snapshot::capture(
            r.mech.state(),
            &r.filter.kf().checkpoint(),
            &r.dr.position(),
            [self.nav_seq, self.status_seq],
            Some([r.filter.scale(), m.pitch_rad, m.yaw_rad]),
            true,
        ))
    }

    /// Resumes from a snapshot instead of re-navigating an alignment window (a restarted
    /// filter process); the first IMU sample bridges the outage as the velocity navigator's
    /// does.
    pub fn resume(&mut self, s: &crate::Snapshot) -> Result<(), StartError> {
        if self.run.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        let invalid = |why: String| StartError::Invalid {
            seq: s.nav_seq,
            why,
        };
        let Some([k, pitch, yaw]) = s.ldv_calibration else {
            return Err(invalid(
                "not a beam-level snapshot (no LDV calibration)".into(),
            ));
        };
        if s.p.len() != NB * NB {
            return Err(invalid(format!("covariance is not {NB} × {NB}")));
        }
        let state = NavState {
            t_ns: s.t_ns,
            pos: Geodetic {
                lat_rad: s.pos[0],
                lon_rad: s.pos[1],
                height_m: s.pos[2],
            },
            vel_enu: Vector3::from(s.vel_enu_m_per_s),
            q_nb: quat_from_array(&s.q_nb),
        };
        let mut bc = beam_config(&self.cfg, &self.cfg.ldv.mounting);
        bc.scale0 = k;
        bc.mounting0 = Euler {
            pitch_rad: pitch,
            yaw_rad: yaw,
            ..bc.mounting0
        };
        let filter_refused = |source| StartError::Filter {
            seq: s.nav_seq,
            source,
        };
        let mut filter = BeamFilter::new(bc, &state.pos).map_err(filter_refused)?;
        filter
            .kf_mut()
            .restore(&s.checkpoint())
            .map_err(filter_refused)?;
        let dr_pos = s.dr_position();
        self.run = Some(Box::new(Running {
            fe: Frontend::new(&self.cfg),
            pacer: crate::navigator::paced(&self.cfg),
            mech: Mechanization::new(state),
            filter,
            dr: DeadReckoner::new(dr_pos, s.t_ns),
            last_ldv_ns: s.t_ns,
            last_aided_ns: s.t_ns,
            last_fix_ns: None,
            bridge_pending: true,
            resumed_until_ns: 0,
            gap: GapBridge::default(),
            next_mark_ns: u64::MAX,
            marks: Vec::new(),
        }));
        self.buffer.clear();
        self.nav_seq = s.nav_seq;
        self.status_seq = s.status_seq;
        Ok(())
    }
}
