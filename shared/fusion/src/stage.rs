//! The navigation filter's stage: the navigator of the configured mode behind the hand-over
//! cut, fed samples of every stream in processing order ([`Sample::key`]).
//!
//! The in-motion alignment (eq 8–24) completes on one input sample, its *trigger*, and names it
//! in the COMPLETE [`AlignmentSolution`]. The navigator must see every sample up to and
//! including the trigger as bookkeeping, then the hand-over (the window's TRACK epochs and the
//! COMPLETE solution), then every later sample as navigation. Where the aligner runs decides
//! only when the COMPLETE solution arrives:
//!
//! - in one process ([`crate::Fusion`]) right after the trigger, so nothing is held;
//! - in the navfilter service, whenever the align service's message comes in — before or
//!   after the samples around the trigger, which the stage holds until it knows the cut.
//!
//! This type makes that cut for both, so the offline runner and the services give the
//! navigator the same calls in the same order (the byte-identical replay tests). It holds no
//! clock and does no I/O.

use std::collections::VecDeque;

use ldvnav_samples::{AlignmentSolution, Sample, align_phase};

use crate::NavHalf;
use crate::SampleSink;
use crate::{Outputs, SampleError, Snapshot, StartError};

/// See the module documentation.
pub struct NavStage {
    navigator: NavHalf,
    /// Samples received before the hand-over is known (oldest first).
    held: VecDeque<Sample>,
    /// Samples held at most; beyond, the oldest goes to the navigator's bookkeeping.
    hold_max: usize,
    /// A hand-over whose trigger sample has not been passed yet.
    pending: Option<AlignmentSolution>,
    /// The completed window's TRACK epochs and its COMPLETE solution.
    window: Vec<AlignmentSolution>,
    /// The hand-over came after samples past its trigger were already bookkeeping.
    late: Option<LateStart>,
}

/// A hand-over that arrived after the samples it cuts at had already left the hold (a filter
/// started or restarted late): navigation starts at the first sample still held, not at the
/// trigger. Not byte-identical with an offline run; the caller says so.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LateStart {
    /// The trigger the alignment names [ns].
    pub trigger_t_ns: u64,
    /// The first sample navigation starts from [ns].
    pub first_t_ns: u64,
}

impl NavStage {
    /// A stage holding up to `hold_max` samples until the hand-over is known: 0 when the
    /// aligner runs in the same process (its COMPLETE solution always comes right after the
    /// trigger); in a separate process more than the aligner can lag behind.
    pub fn new(navigator: NavHalf, hold_max: usize) -> Self {
        Self {
            navigator,
            held: VecDeque::new(),
            hold_max,
            pending: None,
            window: Vec::new(),
            late: None,
        }
    }

    /// The navigator.
    pub fn navigator(&self) -> &NavHalf {
        &self.navigator
    }

    /// The navigator, mutable (the beam navigator's smoother and accessors).
    pub fn navigator_mut(&mut self) -> &mut NavHalf {
        &mut self.navigator
    }

    /// True once the filter navigates.
    pub fn is_navigating(&self) -> bool {
        self.navigator.is_navigating()
    }

    /// True while a hand-over is known and its trigger not yet passed.
    pub fn has_hand_over(&self) -> bool {
        self.pending.is_some()
    }

    /// Samples held, waiting for the hand-over.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// A late start, once it happened.
    pub fn late_start(&self) -> Option<LateStart> {
        self.late
    }

    /// Resumes the navigator from a snapshot (a restarted filter): it navigates at once and
    /// any later alignment message is ignored.
    pub fn resume(&mut self, s: &Snapshot) -> Result<(), StartError> {
        self.navigator.resume(s)
    }

    /// The state to resume from after a restart.
    pub fn snapshot(&self) -> Option<Snapshot> {
        self.navigator.snapshot()
    }

    /// True when [`Self::push`] of `s` would start navigation: the beam navigator then
    /// re-navigates the whole window (seconds), which a service runs where it can keep its
    /// heartbeats going.
    pub fn starts_with(&self, s: &Sample) -> bool {
        !self.navigator.is_navigating()
            && self
                .pending
                .is_some_and(|a| s.key() > (a.trigger_t_ns, a.trigger_stream))
    }

    /// True when [`Self::push_align`] of `a` would start navigation (a COMPLETE solution
    /// whose trigger the held samples have passed).
    pub fn align_starts(&self, a: &AlignmentSolution) -> bool {
        self.takes_align()
            && a.phase == align_phase::COMPLETE
            && self
                .held
                .back()
                .is_some_and(|s| s.key() > (a.trigger_t_ns, a.trigger_stream))
    }

    /// Navigator-mode aligners (`gnss-ins` aligns itself) and a stage already navigating or
    /// with its hand-over known take no alignment message.
    fn takes_align(&self) -> bool {
        !self.navigator.aligns_itself() && !self.navigator.is_navigating() && self.pending.is_none()
    }

    /// One alignment message, in the order the aligner published them. A COMPLETE solution
    /// fixes the cut: held samples up to its trigger become bookkeeping, and if a later
    /// sample is already held, navigation starts now.
    pub fn push_align(
        &mut self,
        a: &AlignmentSolution,
        out: &mut Outputs,
        rejected: &mut Vec<SampleError>,
    ) {
        if !self.takes_align() {
            return;
        }
        match a.phase {
            // The window's epochs, for the beam navigator's re-navigation.
            align_phase::TRACK => self.window.push(*a),
            align_phase::FAILED => self.window.clear(),
            align_phase::COMPLETE => {
                self.window.push(*a);
                self.pending = Some(*a);
                if let Some(first) = self.held.front()
                    && first.key() > (a.trigger_t_ns, a.trigger_stream)
                {
                    self.late = Some(LateStart {
                        trigger_t_ns: a.trigger_t_ns,
                        first_t_ns: first.t_ns(),
                    });
                }
                while let Some(s) = self.held.pop_front() {
                    self.feed(&s, out, rejected);
                }
            }
            _ => {}
        }
    }

    /// One input sample in processing order.
    pub fn push(&mut self, s: &Sample, out: &mut Outputs, rejected: &mut Vec<SampleError>) {
        let holding = !self.navigator.is_navigating()
            && self.pending.is_none()
            && !self.navigator.aligns_itself();
        if holding && self.hold_max > 0 {
            self.held.push_back(*s);
            if self.held.len() > self.hold_max
                && let Some(old) = self.held.pop_front()
            {
                self.feed(&old, out, rejected);
            }
            return;
        }
        self.feed(s, out, rejected);
    }

    /// A sample past the hold: the hand-over first if this sample is past the trigger.
    fn feed(&mut self, s: &Sample, out: &mut Outputs, rejected: &mut Vec<SampleError>) {
        // Refused: the navigator keeps doing its bookkeeping and the refusal is the caller's
        // to report (no output follows).
        if self.starts_with(s)
            && let Some(a) = self.pending.take()
            && let Err(e) = self.navigator.start_with(&self.window, out, rejected)
        {
            rejected.push(SampleError::HandOver {
                t_ns: a.trigger_t_ns,
                source: e,
            });
        }
        if let Err(e) = self.navigator.push(s, out) {
            rejected.push(e);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CalibrationFile, SensorFile};
    use crate::{Aligner, Mode};
    use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

    /// Samples and alignment messages of the first 110 s of the smoke drive (its 60 s window, after 30 s parked,
    /// completes inside), in processing order.
    fn smoke(
        mode: Mode,
    ) -> (
        crate::FusionConfig,
        Vec<Sample>,
        Vec<(usize, AlignmentSolution)>,
    ) {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let sc = Scenario::load(root.join("config/scenarios/smoke.toml")).unwrap();
        let sheet = SensorFile::load(&root.join("config/sensors/smoke.toml")).unwrap();
        let cfg = sheet.to_config(mode, sc.start.pos, &CalibrationFile::default());
        let sim = Simulator::new(&sc, SimOptions::default()).unwrap();
        let mut samples: Vec<Sample> = sim
            .filter_map(|s| match s {
                SimSample::Imu(i) => Some(Sample::Imu(i)),
                SimSample::Ldv(l) => Some(Sample::Ldv(l)),
                _ => None,
            })
            .take_while(|s| s.t_ns() < 110_000_000_000)
            .collect();
        samples.sort_by_key(|s| s.key());
        // Where each alignment message appears: after the sample whose push produced it.
        let mut aligner = Aligner::new(cfg).unwrap();
        let mut out = Outputs::default();
        let mut align = Vec::new();
        for (k, s) in samples.iter().enumerate() {
            out.clear();
            let _ = match s {
                Sample::Imu(i) => aligner.push_imu(i, &mut out),
                Sample::Ldv(l) => aligner.push_ldv(l, &mut out),
                Sample::Gps(_) => Ok(()),
            };
            align.extend(out.align.iter().map(|a| (k, *a)));
        }
        assert!(
            align.iter().any(|(_, a)| a.phase == align_phase::COMPLETE),
            "the smoke window completes within 110 s"
        );
        (cfg, samples, align)
    }

    /// Runs a stage whose alignment messages arrive `lag` samples after the sample that
    /// produced them; returns every navigation output's bytes (as `Debug`) and the rejections.
    fn run(mode: Mode, hold_max: usize, lag: usize) -> (Vec<String>, usize, Option<LateStart>) {
        let (cfg, samples, align) = smoke(mode);
        let mut stage = NavStage::new(NavHalf::new(cfg, false).unwrap(), hold_max);
        let mut out = Outputs::default();
        let mut rejected = Vec::new();
        let (mut nav, mut status) = (Vec::new(), Vec::new());
        let mut next_align = 0;
        for (k, s) in samples.iter().enumerate() {
            out.clear();
            stage.push(s, &mut out, &mut rejected);
            while next_align < align.len() && align[next_align].0 + lag <= k {
                stage.push_align(&align[next_align].1, &mut out, &mut rejected);
                next_align += 1;
            }
            nav.extend(out.nav.iter().map(|x| format!("{x:?}")));
            status.extend(out.status.iter().map(|x| format!("{x:?}")));
        }
        assert!(stage.is_navigating(), "{mode:?} lag {lag}");
        // Per stream: a late hand-over emits several samples' outputs in one call.
        nav.extend(status);
        (nav, rejected.len(), stage.late_start())
    }

    /// The contract of the stage: wherever the hand-over arrives — at once (one process), or
    /// hundreds of samples later (another process) — the navigator gives the same outputs,
    /// provided the hold covers the lag.
    #[test]
    fn the_cut_does_not_depend_on_when_the_hand_over_arrives() {
        for mode in [Mode::Ldv2d, Mode::LdvBeam] {
            let (at_once, rej0, late0) = run(mode, 0, 0);
            assert!(!at_once.is_empty());
            assert_eq!(late0, None);
            for lag in [1, 17, 600] {
                let (lagged, rej, late) = run(mode, 36_000, lag);
                assert_eq!(late, None, "{mode:?} lag {lag}");
                assert_eq!(rej, rej0, "{mode:?} lag {lag}");
                assert_eq!(lagged.len(), at_once.len(), "{mode:?} lag {lag}");
                assert!(lagged == at_once, "{mode:?} lag {lag}: outputs differ");
            }
        }
    }

    /// A hold too short for the lag loses the samples around the trigger: navigation still
    /// starts, at the first held sample, and the stage says so.
    #[test]
    fn a_hand_over_later_than_the_hold_is_a_late_start() {
        let (_, _, late) = run(Mode::Ldv2d, 10, 600);
        let late = late.expect("a late start is reported");
        assert!(late.first_t_ns > late.trigger_t_ns, "{late:?}");
    }

    /// Mode ldv2d without a calibration file snapshots its 18 states and the installation
    /// estimate; a fresh navigator of the same kind resumes exactly that (its own snapshot
    /// right after is the same), and the paper's 15-state filter refuses it and vice versa.
    #[test]
    fn an_installation_state_snapshot_resumes_only_its_own_kind() {
        let (cfg, samples, align) = smoke(Mode::Ldv2d);
        assert!(cfg.ldv.installation_states);
        let mut stage = NavStage::new(NavHalf::new(cfg, false).unwrap(), 0);
        let (mut out, mut rejected) = (Outputs::default(), Vec::new());
        let mut next_align = 0;
        for (k, s) in samples.iter().enumerate() {
            out.clear();
            stage.push(s, &mut out, &mut rejected);
            while next_align < align.len() && align[next_align].0 <= k {
                stage.push_align(&align[next_align].1, &mut out, &mut rejected);
                next_align += 1;
            }
        }
        let snap = stage.snapshot().expect("navigating at 110 s");
        assert_eq!(snap.p.len(), 18 * 18);
        assert_eq!(snap.gyro_z_coupling, None);
        let cal = snap.ldv_calibration.expect("the installation estimate");
        // 20 s of driving moved the estimate off the nominal installation (scale 0, mounting 0).
        assert!(cal.iter().any(|x| x.abs() > 1e-5), "{cal:?}");
        let mut again = NavHalf::new(cfg, false).unwrap();
        again.resume(&snap).unwrap();
        assert_eq!(again.snapshot().as_ref(), Some(&snap));
        let mut paper_cfg = cfg;
        paper_cfg.ldv.installation_states = false;
        let mut paper = NavHalf::new(paper_cfg, false).unwrap();
        assert!(matches!(
            paper.resume(&snap),
            Err(StartError::Invalid { .. })
        ));
        let mut paper_run = NavHalf::new(paper_cfg, false).unwrap();
        let mut fifteen = snap.clone();
        fifteen.p = vec![0.0; 15 * 15];
        for i in 0..15 {
            fifteen.p[i * 15 + i] = 1e-6;
        }
        fifteen.ldv_calibration = None;
        paper_run.resume(&fifteen).unwrap();
        let mut online = NavHalf::new(cfg, false).unwrap();
        assert!(matches!(
            online.resume(&fifteen),
            Err(StartError::Invalid { .. })
        ));
        // The right size without the installation estimate, or with one out of range.
        let mut bare = snap.clone();
        bare.ldv_calibration = None;
        let mut online = NavHalf::new(cfg, false).unwrap();
        assert!(matches!(
            online.resume(&bare),
            Err(StartError::Invalid { .. })
        ));
        let mut wild = snap.clone();
        wild.ldv_calibration = Some([f64::NAN, 0.0, 0.0]);
        assert!(matches!(
            online.resume(&wild),
            Err(StartError::Invalid { .. })
        ));
        // The estimate is the beam filter's kind (k of the beams), carried exactly.
        let mut moved = snap.clone();
        moved.ldv_calibration = Some([cal[0] + 1e-4, cal[1] - 1e-4, cal[2] + 2e-4]);
        online.resume(&moved).unwrap();
        let back = online.snapshot().unwrap().ldv_calibration.unwrap();
        let want = moved.ldv_calibration.unwrap();
        assert!(
            (0..3).all(|i| (back[i] - want[i]).abs() < 1e-15),
            "{back:?} {want:?}"
        );
    }
}
