//! What the replica keeps of a navigation run: the solutions its error series are computed
//! from, and the few filter statuses its figures read. A 2.2 h run at 200 Hz is 1.6 M solutions
//! (about 300 MB); the table needs two of them per evaluated second.

use ldvnav_eval::{RefPoint, reference_epochs};
use ldvnav_samples::{AlignmentSolution, FilterStatus, NavSolution, align_phase, filter_decision};

use crate::common::OutputFilter;

/// Time of a sample as the evaluation sees it (`evaluate::nav_points`): the same expression,
/// so that the comparisons below are the evaluation's own.
fn t_s(t_ns: u64) -> f64 {
    t_ns as f64 * 1e-9
}

/// Which filter statuses a run keeps.
#[derive(Debug, Clone, Copy)]
pub enum StatusKeep {
    /// None.
    Nothing,
    /// Every one (the figures of the first seed).
    All,
    /// The last one only (the final calibration estimate).
    Last,
    /// The first at or after `from_ns` that reports `beam` excluded (the detection delay).
    FirstExcluded {
        /// Beam index of `filter_decision::excluded`.
        beam: u32,
        /// Fault start [ns].
        from_ns: u64,
    },
}

/// Keeps the solutions the evaluation against `refs` (truth and GPS) interpolates between:
/// for each reference epoch of [`reference_epochs`], the last solution at or before it and the
/// next one, plus the first solution of the run. `evaluate::evaluate` of the whole drive (the
/// alignment track, kept whole, then these) then gives bit for bit the report of the whole
/// output: `nav_at` finds the same two neighbours in the subsequence, and everything else it
/// reads is the first point's time.
pub struct RowKeep<'a> {
    refs: [&'a [RefPoint]; 2],
    status: StatusKeep,
    first_track_s: Option<f64>,
    /// Reference epochs in time order, once the first solution fixed the start.
    epochs: Option<Vec<f64>>,
    next: usize,
    prev: Option<(NavSolution, bool)>,
    last_status: Option<FilterStatus>,
    /// With a plot step: every step-th solution of the whole drive (alignment track first).
    plot: Option<(usize, Vec<NavSolution>)>,
    /// Alignment-track times seen [ns].
    track_ns: Vec<u64>,
    /// Index of the next solution in the whole drive.
    index: usize,
}

impl<'a> RowKeep<'a> {
    /// Keeps what the evaluation against `truth` and `gps` needs, and `status`.
    pub fn new(truth: &'a [RefPoint], gps: &'a [RefPoint], status: StatusKeep) -> Self {
        Self {
            refs: [truth, gps],
            status,
            first_track_s: None,
            epochs: None,
            next: 0,
            prev: None,
            last_status: None,
            plot: None,
            track_ns: Vec::new(),
            index: 0,
        }
    }

    /// Also keeps every `step`-th solution of the whole drive (what the route figure draws),
    /// for [`RowKeep::take_plot`].
    pub fn plot_every(mut self, step: usize) -> Self {
        self.plot = Some((step.max(1), Vec::new()));
        self
    }

    /// The solutions [`RowKeep::plot_every`] kept: every step-th of the whole drive after its
    /// alignment track (the track itself is in the run's alignment output).
    pub fn take_plot(&mut self) -> Vec<NavSolution> {
        self.plot.take().map(|p| p.1).unwrap_or_default()
    }

    fn epochs_from(&self, from_s: f64) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .refs
            .iter()
            .flat_map(|r| reference_epochs(r, from_s).map(|p| p.t_s))
            .collect();
        v.sort_by(f64::total_cmp);
        v
    }
}

impl OutputFilter for RowKeep<'_> {
    fn align(&mut self, a: &AlignmentSolution) {
        if a.phase == align_phase::TRACK || a.phase == align_phase::COMPLETE {
            let t = t_s(a.t_ns);
            self.first_track_s = Some(self.first_track_s.map_or(t, |f| f.min(t)));
            if self.plot.is_some() {
                self.track_ns.push(a.t_ns);
            }
        }
    }

    fn nav(&mut self, n: &NavSolution, kept: &mut Vec<NavSolution>) {
        let t = t_s(n.t_ns);
        let mut keep = false;
        if self.epochs.is_none() {
            // The whole drive's track part (`whole_drive`), decimated as the figure draws it.
            self.index = self.track_ns.iter().filter(|&&x| x < n.t_ns).count();
            self.track_ns = Vec::new();
            // The whole drive starts with the alignment track when there is one before this
            // first solution (`whole_drive`), and the evaluation starts there.
            let from = self.first_track_s.filter(|&f| f < t).unwrap_or(t);
            self.epochs = Some(self.epochs_from(from));
            keep = true;
        }
        let epochs = self.epochs.as_deref().unwrap_or_default();
        // Epochs before this solution: the previous one is the last at or before them (the
        // earlier epochs were passed when it arrived), this one the next.
        while self.next < epochs.len() && epochs[self.next] < t {
            if let Some((p, kept_p)) = &mut self.prev
                && !*kept_p
            {
                kept.push(*p);
                *kept_p = true;
            }
            keep = true;
            self.next += 1;
        }
        if keep {
            kept.push(*n);
        }
        if let Some((step, plot)) = &mut self.plot {
            if self.index.is_multiple_of(*step) {
                plot.push(*n);
            }
            self.index += 1;
        }
        self.prev = Some((*n, keep));
    }

    fn status(&mut self, s: &FilterStatus, kept: &mut Vec<FilterStatus>) {
        match self.status {
            StatusKeep::Nothing => {}
            StatusKeep::All => kept.push(*s),
            StatusKeep::Last => self.last_status = Some(*s),
            StatusKeep::FirstExcluded { beam, from_ns } => {
                if kept.is_empty()
                    && s.t_ns >= from_ns
                    && s.decisions & filter_decision::excluded(beam) != 0
                {
                    kept.push(*s);
                }
            }
        }
    }

    fn finish(&mut self, nav: &mut Vec<NavSolution>, status: &mut Vec<FilterStatus>) {
        // Epochs at or after the last solution read the last one.
        if let Some((p, false)) = self.prev.take() {
            nav.push(p);
        }
        if let Some(s) = self.last_status.take() {
            status.push(s);
        }
    }

    fn nav_capacity(&self, _n_imu: usize) -> usize {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::common::{KeepAll, NavOptions, SMOKE_SENSORS, navigate_filtered, simulate};
    use crate::evaluate::{PosSource, evaluate, gps_points, truth_points};
    use ldvnav_fusion::Mode;
    use ldvnav_fusion::config::{CalibrationFile, SensorFile};
    use ldvnav_sim::{Scenario, SimOptions};

    /// The evaluation of what [`RowKeep`] keeps equals the evaluation of the whole output, to
    /// the bit: the 2-D filter, and the beam-level filter forward and smoothed, on the smoke
    /// drive (filter and dead-reckoned positions).
    #[test]
    fn kept_solutions_evaluate_exactly_as_the_whole_output() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let scn = Scenario::load(root.join("config/scenarios/smoke.toml")).unwrap();
        let sheet = SensorFile::parse_str("smoke", SMOKE_SENSORS).unwrap();
        let opts = SimOptions {
            noise_seed: 3,
            vehicle_seed: 1,
            perfect: false,
        };
        let (d, _) = simulate(&scn, opts, "smoke").unwrap();
        let (tr, gp) = (truth_points(&d.truth), gps_points(&d.gps));
        for (mode, smooth) in [(Mode::Ldv2d, false), (Mode::LdvBeam, true)] {
            let cfg = sheet.to_config(mode, scn.start.pos, &CalibrationFile::default());
            let nav = NavOptions {
                gps: &d.gps,
                smooth,
            };
            let whole = navigate_filtered(cfg, &d.imu, &d.ldv, nav, &mut KeepAll).unwrap();
            let mut keep = RowKeep::new(&tr, &gp, StatusKeep::Last);
            let kept = navigate_filtered(cfg, &d.imu, &d.ldv, nav, &mut keep).unwrap();
            assert!(kept.nav.len() * 50 < whole.nav.len(), "{}", kept.nav.len());
            assert_eq!(kept.status.len(), 1);
            assert_eq!(kept.status.last(), whole.status.last());
            let mut pairs = vec![(whole.whole_drive(), kept.whole_drive())];
            if smooth {
                pairs.push((
                    whole.whole_drive_smoothed().unwrap(),
                    kept.whole_drive_smoothed().unwrap(),
                ));
            }
            for (w, k) in &pairs {
                for src in [PosSource::Filter, PosSource::DeadReckoning] {
                    let a = evaluate(&tr, &gp, w, src).unwrap();
                    let b = evaluate(&tr, &gp, k, src).unwrap();
                    assert!(a.truth.epochs > 100);
                    assert_eq!(a.truth, b.truth, "{mode:?}");
                    assert_eq!(
                        a.vs_gps.max_horizontal_error_m,
                        b.vs_gps.max_horizontal_error_m
                    );
                    assert_eq!(a.series.horizontal_m, b.series.horizontal_m);
                    assert_eq!(a.series.t_s, b.series.t_s);
                }
            }
        }
    }
}
