//! [`NavHalf`]: the navigation half of the configured mode, the one type the stage, `Fusion`
//! and the navfilter service drive.

use ldvnav_samples::{AlignmentSolution, GpsFix, ImuIncrement, LdvDoppler};

use crate::SampleSink;
use crate::beam::BeamNavigator;
use crate::navigator::{StartError, complete_of};
use crate::{Counters, FusionConfig, FusionError, Navigator, Outputs, SampleError};

/// The navigation half of the configured mode: the velocity [`Navigator`] (paper modes) or
/// the [`BeamNavigator`] (mode `ldv-beam`). [`crate::Fusion`] runs it in one process, the
/// navfilter service in its own.
pub enum NavHalf {
    /// Paper modes.
    Velocity(Box<Navigator>),
    /// Modes `ldv2d` and `ldv1d` with the LDV's installation errors as states (no
    /// calibration file).
    VelocityOnline(Box<Navigator<{ ldvnav_nav::kf_beam::NL }>>),
    /// Mode `ldv-beam`.
    Beam(Box<BeamNavigator>),
    /// Mode `gnss-ins` (no LDV, aligned from GNSS).
    Gnss(Box<crate::gnss::GnssNavigator>),
}

impl NavHalf {
    /// The half for `cfg.mode`; `smoothing` records the beam filter's pass for the smoother.
    pub fn new(cfg: FusionConfig, smoothing: bool) -> Result<Self, FusionError> {
        Ok(match cfg.mode {
            crate::Mode::LdvBeam | crate::Mode::LdvGnss => {
                NavHalf::Beam(Box::new(BeamNavigator::new(cfg, smoothing)?))
            }
            crate::Mode::GnssIns => NavHalf::Gnss(Box::new(crate::gnss::GnssNavigator::new(cfg)?)),
            _ if cfg.ldv.installation_states => {
                NavHalf::VelocityOnline(Box::new(Navigator::new(cfg)?))
            }
            _ => NavHalf::Velocity(Box::new(Navigator::new(cfg)?)),
        })
    }

    /// Starts from the alignment messages of the completed window (its TRACK epochs, then the
    /// COMPLETE hand-over, as the aligner publishes them); the beam navigator's re-navigated
    /// window is appended to `out`, the refusals of its samples to `rejected`.
    pub fn start_with(
        &mut self,
        align: &[AlignmentSolution],
        out: &mut Outputs,
        rejected: &mut Vec<SampleError>,
    ) -> Result<(), StartError> {
        let a = complete_of(align)?;
        match self {
            NavHalf::Velocity(n) => n.start(a),
            NavHalf::VelocityOnline(n) => n.start(a),
            NavHalf::Beam(n) => n.start(align, out, rejected),
            // Aligns itself from GNSS: an LDV alignment is not its start.
            NavHalf::Gnss(_) => Ok(()),
        }
    }

    /// The state to resume from after a restart.
    pub fn snapshot(&self) -> Option<crate::Snapshot> {
        match self {
            NavHalf::Velocity(n) => n.snapshot(),
            NavHalf::VelocityOnline(n) => n.snapshot(),
            NavHalf::Beam(n) => n.snapshot(),
            NavHalf::Gnss(_) => None,
        }
    }

    /// Resumes from a snapshot of the same kind of navigator.
    pub fn resume(&mut self, s: &crate::Snapshot) -> Result<(), StartError> {
        match self {
            NavHalf::Velocity(n) => n.resume(s),
            NavHalf::VelocityOnline(n) => n.resume(s),
            NavHalf::Beam(n) => n.resume(s),
            NavHalf::Gnss(_) => Err(StartError::NotComplete {
                seq: s.nav_seq,
                phase: 0,
            }),
        }
    }

    /// True for the mode that aligns itself from GNSS (`gnss-ins`): no LDV alignment is its
    /// start, so nothing waits for one.
    pub fn aligns_itself(&self) -> bool {
        matches!(self, NavHalf::Gnss(_))
    }

    #[allow(missing_docs)]
    pub fn beam(&mut self) -> Option<&mut BeamNavigator> {
        match self {
            NavHalf::Velocity(_) | NavHalf::VelocityOnline(_) | NavHalf::Gnss(_) => None,
            NavHalf::Beam(n) => Some(n),
        }
    }
}

impl NavHalf {
    /// The navigator of the mode, as what every navigator is.
    fn sink(&self) -> &dyn SampleSink {
        match self {
            NavHalf::Velocity(n) => n.as_ref(),
            NavHalf::VelocityOnline(n) => n.as_ref(),
            NavHalf::Beam(n) => n.as_ref(),
            NavHalf::Gnss(n) => n.as_ref(),
        }
    }

    fn sink_mut(&mut self) -> &mut dyn SampleSink {
        match self {
            NavHalf::Velocity(n) => n.as_mut(),
            NavHalf::VelocityOnline(n) => n.as_mut(),
            NavHalf::Beam(n) => n.as_mut(),
            NavHalf::Gnss(n) => n.as_mut(),
        }
    }
}

impl SampleSink for NavHalf {
    fn counters(&self) -> Counters {
        self.sink().counters()
    }

    fn is_navigating(&self) -> bool {
        self.sink().is_navigating()
    }

    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        self.sink_mut().push_imu(s, out)
    }

    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        self.sink_mut().push_ldv(s, out)
    }

    fn push_gps(&mut self, s: &GpsFix, out: &mut Outputs) -> Result<(), SampleError> {
        self.sink_mut().push_gps(s, out)
    }
}
