//! The fixed-interval smoother over the beam navigator's forward pass (`ldvnav run --smooth`).

use ldvnav_nav::attitude::{quat_from_array, quat_to_array, quat_to_euler, rotvec_to_quat};
use ldvnav_nav::kf::idx;
use ldvnav_nav::kf_beam::{NB, aug};
use ldvnav_nav::smoother::{self, Smoothed};
use ldvnav_samples::{NavSolution, nav_mode};
use nalgebra::{SVector, Vector3};

use super::BeamNavigator;

/// The smoother's result: one entry per mark, in time order.
#[derive(Debug, Clone, Default)]
pub struct Smoothing {
    /// Mark time, the smoothed error of the forward state just after that epoch's feedback,
    /// and the forward correction applied at that epoch.
    pub(super) marks: Vec<(u64, Smoothed<NB>, SVector<f64, NB>)>,
}

impl Smoothing {
    /// Number of marks.
    pub fn len(&self) -> usize {
        self.marks.len()
    }

    /// True without marks.
    pub fn is_empty(&self) -> bool {
        self.marks.is_empty()
    }

    /// Smoothed LDV calibration at each mark: (t_ns, [k, θ_m, ψ_m] corrections to subtract
    /// from the forward estimates, their smoothed 1σ).
    pub fn calibration_corrections(&self) -> Vec<(u64, [f64; 3], [f64; 3])> {
        let ix = [aug::SCALE, aug::MOUNT_PITCH, aug::MOUNT_HEADING];
        self.marks
            .iter()
            .map(|(t, s, _)| {
                (
                    *t,
                    ix.map(|i| s.error[i]),
                    ix.map(|i| s.p[(i, i)].max(0.0).sqrt()),
                )
            })
            .collect()
    }

    /// Applies the smoothed corrections to forward navigation solutions (any order; those
    /// outside the marked span are left alone). A solution at time t between marks j and j+1
    /// gets the correction interpolated between ê_j (state after the feedback at j) and
    /// ê_j+1 + c_j+1 (the forward correction c at j+1: the solution stamped at an LDV epoch is
    /// the state before that epoch's feedback). The forward filter's own, much smaller,
    /// corrections at the epochs in between are not undone.
    pub fn apply(&self, nav: &mut [NavSolution]) {
        if self.marks.len() < 2 {
            return;
        }
        let t0 = self.marks[0].0;
        let t1 = self.marks[self.marks.len() - 1].0;
        for s in nav.iter_mut() {
            if s.t_ns <= t0 || s.t_ns > t1 || s.mode != nav_mode::LDV_BEAM {
                continue;
            }
            let j = self.marks.partition_point(|m| m.0 < s.t_ns) - 1;
            let (ta, a, _) = &self.marks[j];
            let (tb, b, cb) = &self.marks[j + 1];
            let w = (s.t_ns - ta) as f64 / (tb - ta) as f64;
            let e = a.error * (1.0 - w) + (b.error + cb) * w;
            let pos_var = a.p.diagonal() * (1.0 - w) + b.p.diagonal() * w;
            correct_solution(s, &e, &pos_var);
        }
    }
}

fn correct_solution(s: &mut NavSolution, e: &SVector<f64, NB>, var: &SVector<f64, NB>) {
    s.lat_rad -= e[idx::LAT];
    s.lon_rad -= e[idx::LON];
    s.height_m -= e[idx::HGT];
    for k in 0..3 {
        s.vel_enu_m_per_s[k] -= e[idx::VEL + k];
    }
    let phi = Vector3::new(e[idx::ATT], e[idx::ATT + 1], e[idx::ATT + 2]);
    let q = rotvec_to_quat(&phi) * quat_from_array(&s.q_nb);
    let eul = quat_to_euler(&q);
    s.q_nb = quat_to_array(&q);
    s.pitch_rad = eul.pitch_rad;
    s.roll_rad = eul.roll_rad;
    s.heading_rad = eul.heading_rad();
    let (rm, rn) = ldvnav_nav::earth::radii(s.lat_rad);
    let sd = |i: usize| var[i].max(0.0).sqrt();
    s.pos_std_enu_m = [
        sd(idx::LON) * (rn + s.height_m) * s.lat_rad.cos().abs(),
        sd(idx::LAT) * (rm + s.height_m),
        sd(idx::HGT),
    ];
    for k in 0..3 {
        s.vel_std_enu_m_per_s[k] = sd(idx::VEL + k);
        s.att_std_rad[k] = sd(idx::ATT + k);
    }
}

impl BeamNavigator {
    /// Runs the smoother's backward pass over everything recorded (needs `smoothing`).
    pub fn smoothing(&mut self) -> Smoothing {
        let Some(r) = self.run.as_deref_mut() else {
            return Smoothing::default();
        };
        let intervals = r.filter.kf_mut().take_smoother_intervals();
        let sm = smoother::smooth(&intervals);
        Smoothing {
            marks: sm
                .into_iter()
                .zip(&r.marks)
                .map(|(s, m)| (m.t_ns, s, m.correction))
                .collect(),
        }
    }
}
