//! Fixed-interval (Rauch–Tung–Striebel) smoothing of the closed-loop error-state filter, on a
//! sparse grid of *marks* (e.g. one per second) while the filter updates at the LDV rate.
//!
//! # Why not the textbook RTS pass
//! The textbook pass stores P_k|k, P_k+1|k and Φ_k at every measurement epoch: 100 Hz × 2.2 h
//! × three 18×18 matrices is several GB for the replica drive. Here the forward filter carries,
//! between two marks j and j+1, what the backward pass needs about the interval as a whole
//! (a fixed-lag smoother of the state at mark j):
//!
//! - δ_j = E[e_j | Y_k] − E[e_j | Y_j], the correction the measurements since mark j imply for
//!   the error e_j of the (fed-back) nominal state at mark j;
//! - C = Cov(e_j, e_k | Y_k), the cross-covariance with the current error;
//! - P_lag = Cov(e_j | Y_k).
//!
//! Per prediction C ← C Φᵀ (process noise after j is independent of e_j); per update with gain
//! K_j = C Hᵀ S⁻¹: δ_j += K_j y, C ← C − K_j (H P), P_lag ← P_lag − K_j (C Hᵀ)ᵀ. Feedback
//! shifts only the reference of e_k by a known amount, which changes no covariance.
//!
//! # Backward pass
//! Given e_j+1, e_j is independent of every later measurement (the error dynamics are Markov),
//! so with everything up to mark j+1 conditioned on:
//!
//!   ê_j|N = δ_j + G_j ê_j+1|N,  G_j = C_j P_j+1⁻¹,
//!   P_j|N = P_lag,j + G_j (P_j+1|N − P_j+1) G_jᵀ,
//!
//! where P_j+1 is the filter covariance at mark j+1 and the filter's own estimate of e_j+1 at
//! its mark is zero (closed loop). At the last mark ê = 0, P = P_filter. This is the RTS
//! recursion of the interval's two end points; with a mark at every epoch it is the textbook
//! one (δ_j and C_j then hold one prediction and no update).
//!
//! The smoothed state at a mark is the forward nominal state there minus ê_j|N (the same
//! correction [`crate::kf::ErrorStateKf::feedback`] applies).

use nalgebra::{Cholesky, Const, SMatrix, SVector};

/// The forward-pass accumulator an [`crate::kf::ErrorStateKf`] feeds once smoothing is enabled.
#[derive(Debug, Clone)]
pub struct Tap<const S: usize> {
    t_mark_ns: u64,
    delta: SVector<f64, S>,
    c: SMatrix<f64, S, S>,
    p_lag: SMatrix<f64, S, S>,
    intervals: Vec<Interval<S>>,
}

/// What the forward pass kept about the interval between two marks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval<const S: usize> {
    /// Time of the mark at the interval's start [ns].
    pub t_start_ns: u64,
    /// Time of the mark at its end [ns].
    pub t_end_ns: u64,
    /// δ_j: correction of the start mark's error from the interval's measurements.
    pub delta: SVector<f64, S>,
    /// Cov(e_j, e_j+1 | Y_j+1).
    pub c: SMatrix<f64, S, S>,
    /// Cov(e_j | Y_j+1).
    pub p_lag: SMatrix<f64, S, S>,
    /// Filter covariance at the end mark, P_j+1.
    pub p_end: SMatrix<f64, S, S>,
}

/// One smoothed mark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothed<const S: usize> {
    /// Time of the mark [ns].
    pub t_ns: u64,
    /// ê_j|N: subtract it from the forward nominal state at the mark (as feedback does).
    pub error: SVector<f64, S>,
    /// P_j|N.
    pub p: SMatrix<f64, S, S>,
}

impl<const S: usize> Tap<S> {
    /// A tap whose first mark is at `t_ns`, with the filter covariance `p` there (error
    /// estimate zero: call it right after feedback).
    pub fn new(t_ns: u64, p: &SMatrix<f64, S, S>) -> Self {
        Self {
            t_mark_ns: t_ns,
            delta: SVector::zeros(),
            c: *p,
            p_lag: *p,
            intervals: Vec::new(),
        }
    }

    /// C ← C Φᵀ for Φ = [Φ11 Φ12 0; 0 I 0; 0 0 I] (the filter's structure, `kf::propagate_cov`),
    /// with Φ13 in the top rows of the yaw-rate coupling's columns when `coupling` is given.
    pub(crate) fn predict(
        &mut self,
        phi11: &SMatrix<f64, 9, 9>,
        phi12: &SMatrix<f64, 9, 6>,
        coupling: Option<&(crate::kf::Mat9x3, usize)>,
    ) {
        let mut left: SMatrix<f64, S, 9> = self.c.fixed_view::<S, 9>(0, 0) * phi11.transpose()
            + self.c.fixed_view::<S, 6>(0, 9) * phi12.transpose();
        if let Some((phi13, c)) = coupling {
            left += self.c.fixed_view::<S, 3>(0, *c) * phi13.transpose();
        }
        self.c.fixed_view_mut::<S, 9>(0, 0).copy_from(&left);
    }

    /// One applied update with innovation `y`, matrix `h`, P Hᵀ (prior) and the Cholesky
    /// factor of its innovation covariance.
    pub(crate) fn update<const M: usize>(
        &mut self,
        y: &SVector<f64, M>,
        h: &SMatrix<f64, M, S>,
        ph_t: &SMatrix<f64, S, M>,
        chol: &Cholesky<f64, Const<M>>,
    ) {
        let ch: SMatrix<f64, S, M> = self.c * h.transpose();
        let kj: SMatrix<f64, S, M> = chol.solve(&ch.transpose()).transpose();
        self.delta += kj * y;
        self.c -= kj * ph_t.transpose();
        self.p_lag -= kj * ch.transpose();
    }

    /// Closes the interval at `t_ns` with the filter covariance `p` (error estimate zero:
    /// right after feedback) and opens the next.
    pub fn mark(&mut self, t_ns: u64, p: &SMatrix<f64, S, S>) {
        self.intervals.push(Interval {
            t_start_ns: self.t_mark_ns,
            t_end_ns: t_ns,
            delta: self.delta,
            c: self.c,
            p_lag: self.p_lag,
            p_end: *p,
        });
        *self = Self {
            intervals: core::mem::take(&mut self.intervals),
            ..Self::new(t_ns, p)
        };
    }

    /// The intervals closed so far.
    pub fn intervals(&self) -> &[Interval<S>] {
        &self.intervals
    }

    /// Hands the intervals over (the tap keeps accumulating into an empty list).
    pub fn take_intervals(&mut self) -> Vec<Interval<S>> {
        core::mem::take(&mut self.intervals)
    }
}

/// The backward pass over the intervals of one forward run, in time order. Returns one entry
/// per mark (the first interval's start through the last one's end). An interval whose end
/// covariance is not positive definite (a covariance reset in the forward pass) cuts the
/// recursion: the marks before it are smoothed from there on as if the run ended there.
pub fn smooth<const S: usize>(intervals: &[Interval<S>]) -> Vec<Smoothed<S>> {
    let Some(last) = intervals.last() else {
        return Vec::new();
    };
    let mut out = Vec::with_capacity(intervals.len() + 1);
    let mut e = SVector::<f64, S>::zeros();
    let mut p = last.p_end;
    out.push(Smoothed {
        t_ns: last.t_end_ns,
        error: e,
        p,
    });
    for iv in intervals.iter().rev() {
        match Cholesky::new(iv.p_end) {
            Some(chol) => {
                // G = C P⁻¹, solved: Gᵀ = P⁻¹ Cᵀ.
                let g: SMatrix<f64, S, S> = chol.solve(&iv.c.transpose()).transpose();
                e = iv.delta + g * e;
                p = iv.p_lag + g * (p - iv.p_end) * g.transpose();
            }
            None => {
                e = iv.delta;
                p = iv.p_lag;
            }
        }
        p = (p + p.transpose()) * 0.5;
        out.push(Smoothed {
            t_ns: iv.t_start_ns,
            error: e,
            p,
        });
    }
    out.reverse();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::earth::Geodetic;
    use crate::kf::{Kf, KfConfig, idx};
    use crate::state::NavState;
    use nalgebra::{Matrix3, UnitQuaternion, Vector3};

    /// A car-like run of the 15-state filter: predictions with a varying specific force and a
    /// velocity update every step, feedback after each. Returns the smoothed marks when a mark
    /// is closed every `every` steps.
    fn smoothed_run(every: usize) -> Vec<Smoothed<15>> {
        let mut st = NavState {
            t_ns: 0,
            pos: Geodetic::from_deg(28.2, 112.9, 50.0),
            vel_enu: Vector3::new(3.0, 9.0, 0.0),
            q_nb: UnitQuaternion::from_euler_angles(0.01, -0.02, 0.4),
        };
        let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        kf.enable_smoothing(0);
        let c = st.q_nb.to_rotation_matrix().into_inner();
        for k in 1..=200u64 {
            let s = k as f64 * 0.1;
            let f_n = Vector3::new(0.3 * s.sin(), 1.0 * (0.7 * s).cos(), 9.79);
            kf.predict(&st, &c, &f_n, 0.05).expect("predict");
            // Deterministic pseudo-noise: the smoother's algebra, not statistics, is tested.
            let v_b = c.transpose() * st.vel_enu
                + Vector3::new((1.3 * s).sin(), (2.1 * s).cos(), (0.9 * s).sin()) * 0.01;
            kf.update_velocity(&st, &c, &v_b, &Matrix3::from_diagonal_element(1e-4), None)
                .expect("update");
            kf.feedback(&mut st);
            st.t_ns = k * 50_000_000;
            if (k as usize).is_multiple_of(every) {
                kf.smoother_mark(st.t_ns);
            }
        }
        smooth(&kf.take_smoother_intervals())
    }

    /// With a mark at every epoch the recursion is the textbook RTS pass; with a mark every
    /// tenth epoch the fixed-lag accumulation must give the same smoothed errors at the marks
    /// both have (to round-off), and they must differ from the forward estimate (zero).
    #[test]
    fn sparse_marks_equal_the_dense_rts_pass() {
        let dense = smoothed_run(1);
        let sparse = smoothed_run(10);
        assert_eq!(dense.len(), 201);
        assert_eq!(sparse.len(), 21);
        let mut worst: f64 = 0.0;
        let mut largest: f64 = 0.0;
        for s in &sparse {
            let d = dense
                .iter()
                .find(|d| d.t_ns == s.t_ns)
                .expect("common mark");
            for i in [idx::ATT, idx::ATT + 2, idx::VEL, idx::LAT, idx::ACCEL_BIAS] {
                let scale = d.p[(i, i)].sqrt();
                worst = worst.max((s.error[i] - d.error[i]).abs() / scale);
                largest = largest.max(d.error[i].abs() / scale);
                let rel = (s.p[(i, i)] - d.p[(i, i)]).abs() / d.p[(i, i)];
                assert!(rel < 1e-6, "P[{i}] differs by {rel}");
            }
        }
        println!("sparse vs dense: worst |Δê|/σ {worst:.2e}; largest |ê|/σ {largest:.2}");
        assert!(worst < 1e-6, "{worst}");
        assert!(largest > 0.1, "the smoother did nothing: {largest}");
    }
}
