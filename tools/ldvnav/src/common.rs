//! Shared plumbing of the subcommands: simulation into memory, loading recordings, progress.

use std::path::Path;
use std::process::Child;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use ldvnav_fusion::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
use ldvnav_fusion::{Fusion, FusionConfig, SampleError, SampleSink, run_streams_gps_until};
use ldvnav_nav::earth::Geodetic;
use ldvnav_record::{Recording, Writer, WriterOptions};
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, ImuIncrement, LdvDoppler, NavSolution, TruthState,
};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};

/// A progress bar on stderr that draws only on a terminal (indicatif hides it otherwise).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {percent:>3}% {elapsed}/{eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Sensor streams of one run, in memory.
#[derive(Default)]
pub struct SensorData {
    /// IMU increments.
    pub imu: Vec<ImuIncrement>,
    /// LDV Doppler samples.
    pub ldv: Vec<LdvDoppler>,
    /// GPS fixes.
    pub gps: Vec<GpsFix>,
    /// Truth states.
    pub truth: Vec<TruthState>,
}

/// Metadata names the simulator writes and the other commands read: the record crate's
/// catalogue, plus the three only the CLI writes.
pub mod meta {
    pub use ldvnav_record::metadata::{SCENARIO, VEHICLE_DRAW as VEHICLE};
    /// Seeds and switches.
    pub const SIM: &str = "ldvnav.sim";
    /// Start position (lat_deg, lon_deg, height_m).
    pub const START: &str = "ldvnav.start";
    /// Navigation run settings.
    pub const RUN: &str = "ldvnav.run";
}

/// The repository's root, where the benchmarks find config/ (the scenarios and sheets they
/// run): the current directory or one of its parents holding `config/scenarios/smoke.toml`,
/// else the source tree this binary was built from; an error names both when neither has it.
pub fn repo_root() -> Result<std::path::PathBuf> {
    let marker = Path::new("config/scenarios/smoke.toml");
    let cwd = std::env::current_dir().context("the current directory")?;
    if let Some(d) = cwd.ancestors().find(|d| d.join(marker).is_file()) {
        return Ok(d.to_path_buf());
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    if built.join(marker).is_file() {
        return Ok(built);
    }
    bail!(
        "no {} in {} or its parents, nor in the source tree this binary was built from ({}): \
         run it from the ldvnav repository",
        marker.display(),
        cwd.display(),
        built.display()
    )
}

/// Runs the simulator to the end, collecting every stream.
pub fn simulate(
    scn: &Scenario,
    opts: SimOptions,
    label: &str,
) -> Result<(SensorData, VehicleParams)> {
    let mut sim = Simulator::new(scn, opts).context("building the simulator")?;
    let vehicle = *sim.vehicle();
    let mut d = SensorData::default();
    let pb = progress(1000, label);
    let mut n = 0u64;
    for s in sim.by_ref() {
        match s {
            SimSample::Truth(t) => d.truth.push(t),
            SimSample::Imu(i) => d.imu.push(i),
            SimSample::Ldv(l) => d.ldv.push(l),
            SimSample::Gps(g) => d.gps.push(g),
        }
        n += 1;
        if n.is_multiple_of(100_000) {
            pb.set_position(
                (1000.0 * d.imu.len() as f64 / (scn.duration_s() * scn.imu.rate_hz).max(1.0))
                    as u64,
            );
        }
    }
    pb.finish_and_clear();
    Ok((d, vehicle))
}

/// Start metadata entries for a scenario.
pub fn start_entries(p: &Geodetic) -> std::collections::BTreeMap<String, String> {
    [
        (
            "lat_deg".to_string(),
            format!("{:.12}", p.lat_rad.to_degrees()),
        ),
        (
            "lon_deg".to_string(),
            format!("{:.12}", p.lon_rad.to_degrees()),
        ),
        ("height_m".to_string(), format!("{:.6}", p.height_m)),
    ]
    .into_iter()
    .collect()
}

/// The known start position of a recording (the simulator's `start` metadata).
pub fn start_of(rec: &Recording) -> Result<Geodetic> {
    let [lat, lon, h] = start_deg_of(rec)?;
    Ok(Geodetic::from_deg(lat, lon, h))
}

/// The known start as recorded: latitude [deg], longitude [deg], height [m]. Services are given
/// these same numbers, so their start is bit-identical with the offline runner's.
pub fn start_deg_of(rec: &Recording) -> Result<[f64; 3]> {
    let Some(m) = rec.metadata.get(meta::START) else {
        // A service-set recording carries the scenario file its producers ran
        // (`--meta-file scenario=…`), and so the start.
        let text = rec
            .metadata
            .get(meta::SCENARIO)
            .and_then(|m| m.get("text"))
            .with_context(|| {
                format!(
                    "{}: neither `start` nor `scenario` metadata (the known start position)",
                    rec.path
                )
            })?;
        let scn = Scenario::from_toml_str(text)
            .with_context(|| format!("{}: its scenario metadata", rec.path))?;
        let p = scn.start.pos;
        return Ok([p.lat_rad.to_degrees(), p.lon_rad.to_degrees(), p.height_m]);
    };
    let get = |k: &str| -> Result<f64> {
        m.get(k)
            .with_context(|| format!("{}: start metadata lacks {k}", rec.path))?
            .parse::<f64>()
            .with_context(|| format!("{}: start metadata {k} is not a number", rec.path))
    };
    Ok([get("lat_deg")?, get("lon_deg")?, get("height_m")?])
}

/// Loads a sensor file, or the embedded replica sheet.
pub fn load_sensors(path: Option<&Path>) -> Result<SensorFile> {
    Ok(match path {
        Some(p) => SensorFile::load(p)?,
        None => SensorFile::parse_str(
            "config/sensors/paper-2018.toml (embedded)",
            PAPER_2018_SENSORS,
        )?,
    })
}

/// The smoke drive's sheet (config/sensors/smoke.toml), embedded as the replica's is.
pub const SMOKE_SENSORS: &str = include_str!("../../../config/sensors/smoke.toml");

/// The sensor sheet a recording's scenario names (its `sensor_sheet` key), when it names one:
/// `(where it came from, its text)`. The sheets of the tree are embedded; any other name is
/// looked for in `config/sensors/<name>.toml` under the working directory.
pub fn sheet_of_recording(rec: &Recording) -> Result<Option<(String, String)>> {
    let Some(text) = rec.metadata.get(meta::SCENARIO).and_then(|m| m.get("text")) else {
        return Ok(None);
    };
    let scn = Scenario::from_toml_str(text)
        .with_context(|| format!("{}: its scenario metadata", rec.path))?;
    let Some(name) = scn.sensor_sheet else {
        return Ok(None);
    };
    Ok(Some(match name.as_str() {
        "paper-2018" => (
            "config/sensors/paper-2018.toml (embedded)".into(),
            PAPER_2018_SENSORS.into(),
        ),
        "smoke" => (
            "config/sensors/smoke.toml (embedded)".into(),
            SMOKE_SENSORS.into(),
        ),
        other => {
            let p = Path::new("config/sensors").join(format!("{other}.toml"));
            let t = std::fs::read_to_string(&p).with_context(|| {
                format!(
                    "{}: its scenario names sensor_sheet {other:?}, but {} cannot be read \
                     (give --sensors)",
                    rec.path,
                    p.display()
                )
            })?;
            (p.display().to_string(), t)
        }
    }))
}

/// A file removed when this goes out of scope.
pub struct RemoveOnDrop(pub std::path::PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Loads a calibration file or the identity calibration.
pub fn load_calibration(path: Option<&Path>) -> Result<CalibrationFile> {
    Ok(match path {
        Some(p) => CalibrationFile::load(p)?,
        None => CalibrationFile::default(),
    })
}

/// Output of one navigation run.
#[derive(Default)]
pub struct RunOutput {
    /// Navigation solutions from the hand-over on (forward filter).
    pub nav: Vec<NavSolution>,
    /// Filter status.
    pub status: Vec<FilterStatus>,
    /// Alignment results (window track, hand-over, failures).
    pub align: Vec<AlignmentSolution>,
    /// Rejected input samples.
    pub errors: Vec<SampleError>,
    /// The pipeline's health counters at the end of the run.
    pub counters: ldvnav_fusion::Counters,
    /// With [`NavOptions::smooth`] in mode `ldv-beam`: the smoothed solutions.
    pub smoothed: Option<Vec<NavSolution>>,
    /// With smoothing: the smoothed LDV calibration [k, θ_m, ψ_m] and its 1σ per mark.
    pub smoothed_calibration: Vec<(u64, [f64; 3], [f64; 3])>,
}

impl RunOutput {
    /// The solution over the whole drive: the alignment window's track, then navigation.
    pub fn whole_drive(&self) -> Vec<NavSolution> {
        ldvnav_fusion::whole_drive(&self.align, &self.nav)
    }

    /// The smoothed solution over the whole drive (mode `ldv-beam` with smoothing).
    pub fn whole_drive_smoothed(&self) -> Option<Vec<NavSolution>> {
        self.smoothed
            .as_ref()
            .map(|s| ldvnav_fusion::whole_drive(&self.align, s))
    }
}

/// Options of [`navigate_with`].
#[derive(Default, Clone, Copy)]
pub struct NavOptions<'a> {
    /// GNSS fixes (fused only with `beam.gnss_aiding` in mode `ldv-beam`).
    pub gps: &'a [GpsFix],
    /// Run the fixed-interval smoother after the forward pass (mode `ldv-beam`).
    pub smooth: bool,
}

/// Runs the pipeline over recorded sensor streams.
#[cfg(test)]
pub fn navigate(cfg: FusionConfig, imu: &[ImuIncrement], ldv: &[LdvDoppler]) -> Result<RunOutput> {
    navigate_with(cfg, imu, ldv, NavOptions::default())
}

/// Why a run ends without navigation: the alignment window never completed (no motion, no
/// valid LDV, or the input ends before the window does). Offline and `--services` alike.
pub const NO_ALIGNMENT: &str =
    "the vehicle never moved (or the LDV never reported valid): no alignment, no navigation";

/// Why a `gnss-ins` run ends without navigation.
pub const NO_GNSS_ALIGNMENT: &str = "mode gnss-ins: no GNSS fix while moving at the sheet's \
     gnss_ins.align_speed_m_per_s (or the recording has no GPS stream): no alignment, no navigation";

/// Why a run whose sheet starts from GNSS (`align.solver = "gnss-track"`) ends without one.
pub const NO_TRACK_ALIGNMENT: &str = "align.solver = gnss-track: no GNSS fix while moving at \
     the sheet's gnss_ins.align_speed_m_per_s (or the recording has no GPS stream): no alignment, \
     no navigation";

/// The reason for a run that never aligned, for the configuration it ran.
pub fn no_alignment(cfg: &FusionConfig) -> &'static str {
    if cfg.mode == ldvnav_fusion::Mode::GnssIns {
        NO_GNSS_ALIGNMENT
    } else if cfg.aligns_on_gnss() {
        NO_TRACK_ALIGNMENT
    } else {
        NO_ALIGNMENT
    }
}

/// What a run keeps of its navigation solutions and filter status, in time order (alignment
/// output is always kept whole: it covers the window only). A study that needs a few figures
/// of a run keeps only the samples they are computed from instead of hours of 200 Hz output.
pub trait OutputFilter {
    /// An alignment output, seen before any navigation solution that follows it in time.
    fn align(&mut self, _a: &AlignmentSolution) {}
    /// Appends what is to be kept of `n` to `kept` (everything, by default).
    fn nav(&mut self, n: &NavSolution, kept: &mut Vec<NavSolution>) {
        kept.push(*n);
    }
    /// Appends what is to be kept of `s` to `kept` (everything, by default).
    fn status(&mut self, s: &FilterStatus, kept: &mut Vec<FilterStatus>) {
        kept.push(*s);
    }
    /// After the last output.
    fn finish(&mut self, _nav: &mut Vec<NavSolution>, _status: &mut Vec<FilterStatus>) {}
    /// Room to reserve for the solutions of a run over `n_imu` IMU samples.
    fn nav_capacity(&self, n_imu: usize) -> usize {
        n_imu
    }
}

/// Keeps every output ([`navigate_with`]).
pub struct KeepAll;

impl OutputFilter for KeepAll {}

/// Keeps no navigation solution, only counts them: for a benchmark that times the
/// navigation itself, which would otherwise also time the first touch of hundreds of MB of
/// kept solutions (page faults) and their copies. Filter status and alignment are kept.
#[derive(Debug, Default)]
pub struct CountOnly {
    /// Navigation solutions seen.
    pub nav: u64,
}

impl OutputFilter for CountOnly {
    fn nav(&mut self, _n: &NavSolution, _kept: &mut Vec<NavSolution>) {
        self.nav += 1;
    }
    fn nav_capacity(&self, _n_imu: usize) -> usize {
        0
    }
}

/// Runs the pipeline over recorded sensor streams, with GNSS fixes and the smoother.
pub fn navigate_with(
    cfg: FusionConfig,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    opts: NavOptions<'_>,
) -> Result<RunOutput> {
    navigate_filtered(cfg, imu, ldv, opts, &mut KeepAll)
}

/// [`navigate_with`] keeping what `keep` selects (the smoother is applied to the kept
/// solutions: its correction of a solution depends on that solution's time alone).
pub fn navigate_filtered(
    cfg: FusionConfig,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    opts: NavOptions<'_>,
    keep: &mut dyn OutputFilter,
) -> Result<RunOutput> {
    let mut fusion = Fusion::with_smoothing(cfg, opts.smooth)?;
    let mut out = RunOutput {
        nav: Vec::with_capacity(keep.nav_capacity(imu.len())),
        ..Default::default()
    };
    // Whether the run navigated at all: what `keep` keeps of it may be nothing.
    let mut navigated = false;
    out.errors = run_streams_gps_until(&mut fusion, imu, ldv, opts.gps, |o| {
        for a in &o.align {
            keep.align(a);
        }
        out.align.extend_from_slice(&o.align);
        navigated |= !o.nav.is_empty();
        for n in &o.nav {
            keep.nav(n, &mut out.nav);
        }
        for s in &o.status {
            keep.status(s, &mut out.status);
        }
        true
    });
    keep.finish(&mut out.nav, &mut out.status);
    out.counters = fusion.counters();
    if cfg.mode == ldvnav_fusion::Mode::GnssIns {
        if !navigated {
            bail!("{NO_GNSS_ALIGNMENT}");
        }
    } else if !out
        .align
        .iter()
        .any(|a| a.phase == ldvnav_samples::align_phase::COMPLETE)
    {
        bail!("{}", no_alignment(&cfg));
    }
    if opts.smooth
        && let Some(b) = fusion.beam()
    {
        let sm = b.smoothing();
        let mut nav = out.nav.clone();
        sm.apply(&mut nav);
        out.smoothed = Some(nav);
        // Smoothed calibration = the forward estimate at the mark minus the smoothed error.
        let mut k = 0;
        for (t, e, sd) in sm.calibration_corrections() {
            while k + 1 < out.status.len() && out.status[k].t_ns < t {
                k += 1;
            }
            if let Some(st) = out.status.get(k).filter(|st| st.t_ns == t) {
                let c = st.ldv_calibration;
                out.smoothed_calibration
                    .push((t, [c[0] - e[0], c[1] - e[1], c[2] - e[2]], sd));
            }
        }
    }
    Ok(out)
}

/// Writes a navigation output file.
/// `time_origin_unix_ns`: the input's calendar (its file's time origin), so the navigation
/// file lines up with the drive it came from in a viewer.
pub fn write_nav(
    path: &Path,
    run: &RunOutput,
    run_meta: &std::collections::BTreeMap<String, String>,
    time_origin_unix_ns: u64,
) -> Result<()> {
    write_atomically(path, |tmp| {
        write_nav_to(tmp, run, run_meta, time_origin_unix_ns)
    })
}

/// True when `a` and `b` name the same file (through any path, symbolic or hard link).
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

/// Refuses an output that is one of the command's inputs: no command ever destroys its input.
pub fn refuse_overwriting_input(out: &Path, inputs: &[&Path]) -> Result<()> {
    for i in inputs {
        if same_file(out, i) {
            bail!(
                "--out {} is the input {}: refusing to overwrite it (write elsewhere)",
                out.display(),
                i.display()
            );
        }
    }
    Ok(())
}

/// Writes a file through `write` under a temporary name next to `out`, then renames it to
/// `out`: an interrupted or failed run leaves neither half a file under the output's name nor
/// a destroyed previous output (the rename is atomic within the directory).
///
/// An `out` that exists and is not a regular file (`/dev/null`, a FIFO a viewer reads, a
/// terminal) is written into, never renamed over: a rename would replace the device node or
/// the pipe with a plain file — `--out /dev/null` once did that to a machine's `/dev/null`.
pub fn write_atomically<T>(out: &Path, write: impl FnOnce(&Path) -> Result<T>) -> Result<T> {
    if std::fs::metadata(out).is_ok_and(|m| !m.is_file() && !m.is_dir()) {
        return write(out);
    }
    let name = out
        .file_name()
        .with_context(|| format!("--out {}: not a file name", out.display()))?;
    let tmp = out.with_file_name(format!(
        ".{}.{}.partial",
        name.to_string_lossy(),
        std::process::id()
    ));
    match write(&tmp) {
        Ok(v) => {
            std::fs::rename(&tmp, out)
                .with_context(|| format!("renaming {} to {}", tmp.display(), out.display()))?;
            Ok(v)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

fn write_nav_to(
    path: &Path,
    run: &RunOutput,
    run_meta: &std::collections::BTreeMap<String, String>,
    time_origin_unix_ns: u64,
) -> Result<()> {
    let opts = WriterOptions {
        time_origin_unix_ns,
        ..WriterOptions::default()
    };
    let mut w = Writer::create(path, opts)?;
    w.write_metadata(meta::RUN, run_meta)?;
    // Interleave by time so the file reads back in log-time order.
    let (mut i, mut j, mut k) = (0, 0, 0);
    loop {
        let heads = [
            run.align.get(k).map(|s| s.t_ns),
            run.nav.get(i).map(|s| s.t_ns),
            run.status.get(j).map(|s| s.t_ns),
        ];
        match next_output(heads) {
            Some(OutStream::Align) => {
                w.write(&run.align[k])?;
                k += 1;
            }
            Some(OutStream::Nav) => {
                w.write(&run.nav[i])?;
                i += 1;
            }
            Some(OutStream::Status) => {
                w.write(&run.status[j])?;
                j += 1;
            }
            None => break,
        }
    }
    w.finish()?;
    Ok(())
}

/// The three output streams of a navigation file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum OutStream {
    Align,
    Nav,
    Status,
}

/// Which stream's head goes into a navigation file next, from the heads' times (alignment,
/// solution, status; `None`: nothing left): the earliest, alignment before solution before
/// status at equal times; `None` once every stream is empty. The one rule of every navigation
/// file, whether written at the end ([`write_nav`]) or while navigating ([`NavFileSink`]).
fn next_output(heads: [Option<u64>; 3]) -> Option<OutStream> {
    let [ta, tn, ts] = heads.map(|t| t.unwrap_or(u64::MAX));
    if ta == u64::MAX && tn == u64::MAX && ts == u64::MAX {
        None
    } else if ta <= tn && ta <= ts {
        Some(OutStream::Align)
    } else if tn <= ts {
        Some(OutStream::Nav)
    } else {
        Some(OutStream::Status)
    }
}

/// One output of a run on its way to the writing thread.
enum NavItem {
    Align(AlignmentSolution),
    Nav(NavSolution),
    Status(FilterStatus),
    /// No alignment output follows.
    AlignmentOver,
}

/// What a [`NavFileSink`] counted of the outputs it wrote.
#[derive(Debug, Default, Clone, Copy)]
pub struct NavCounts {
    /// Navigation solutions.
    pub nav: usize,
    /// Filter status messages.
    pub status: usize,
    /// Solutions flagged `IMU_GAP`.
    pub imu_gap_solutions: usize,
}

impl NavCounts {
    /// The counts of a run's collected output.
    pub fn of(run: &RunOutput) -> Self {
        Self {
            nav: run.nav.len(),
            status: run.status.len(),
            imu_gap_solutions: run
                .nav
                .iter()
                .filter(|n| n.health & ldvnav_samples::nav_health::IMU_GAP != 0)
                .count(),
        }
    }
}

/// Writes a navigation file while the run navigates: an [`OutputFilter`] that keeps no
/// solution or status in memory but hands every output to a writing thread
/// ([`crate::write_thread`]), which merges the three streams exactly as [`write_nav`] does.
/// The merge needs the head of every stream that can still grow: the solutions and the status
/// grow until the run ends, the alignment until its COMPLETE hand-over (the aligner publishes
/// nothing after it: `Aligner::is_complete`), or not at all in mode `gnss-ins`, which aligns
/// itself. Only what the heads cannot decide yet waits in the thread's queues (a status
/// interval's worth in the LDV modes, one GNSS interval in `gnss-ins`; a mode without status,
/// `pure-sins`, waits to the end as [`write_nav`] does). So the file is byte for byte
/// [`write_nav`]'s of the same run (`tests::streamed_file_equals_the_file_written_at_the_end`).
pub struct NavFileSink {
    thread: crate::write_thread::WriteThread<NavItem>,
    counts: NavCounts,
    align_over: bool,
}

impl NavFileSink {
    /// Creates the file and starts its writing thread; `mode` tells whether an alignment runs.
    pub fn start(
        path: &Path,
        mode: ldvnav_fusion::Mode,
        run_meta: &std::collections::BTreeMap<String, String>,
        time_origin_unix_ns: u64,
    ) -> Result<Self> {
        let opts = WriterOptions {
            time_origin_unix_ns,
            ..WriterOptions::default()
        };
        let mut w = Writer::create(path, opts)?;
        w.write_metadata(meta::RUN, run_meta)?;
        let thread = crate::write_thread::WriteThread::spawn(move |mut feed| {
            let mut q = MergeQueues::default();
            while let Some(mut batch) = feed.next_batch() {
                for item in batch.drain(..) {
                    match item {
                        NavItem::Align(a) => q.align.push_back(a),
                        NavItem::Nav(n) => q.nav.push_back(n),
                        NavItem::Status(s) => q.status.push_back(s),
                        NavItem::AlignmentOver => q.align_over = true,
                    }
                }
                feed.recycle(batch);
                q.write_decided(&mut w)?;
            }
            q.ended = true;
            q.write_decided(&mut w)?;
            w.finish()?;
            Ok(())
        })?;
        let mut sink = Self {
            thread,
            counts: NavCounts::default(),
            align_over: false,
        };
        if mode == ldvnav_fusion::Mode::GnssIns {
            sink.end_alignment();
        }
        Ok(sink)
    }

    fn end_alignment(&mut self) {
        if !self.align_over {
            self.align_over = true;
            self.thread.push(NavItem::AlignmentOver);
        }
    }

    /// Waits until everything is written and the file finished; what was written.
    pub fn finish(self) -> Result<NavCounts> {
        self.thread.finish()?;
        Ok(self.counts)
    }
}

impl OutputFilter for NavFileSink {
    fn align(&mut self, a: &AlignmentSolution) {
        self.thread.push(NavItem::Align(*a));
        if a.phase == ldvnav_samples::align_phase::COMPLETE {
            self.end_alignment();
        }
    }
    fn nav(&mut self, n: &NavSolution, _kept: &mut Vec<NavSolution>) {
        self.counts.nav += 1;
        if n.health & ldvnav_samples::nav_health::IMU_GAP != 0 {
            self.counts.imu_gap_solutions += 1;
        }
        self.thread.push(NavItem::Nav(*n));
    }
    fn status(&mut self, s: &FilterStatus, _kept: &mut Vec<FilterStatus>) {
        self.counts.status += 1;
        self.thread.push(NavItem::Status(*s));
    }
    fn finish(&mut self, _nav: &mut Vec<NavSolution>, _status: &mut Vec<FilterStatus>) {
        self.thread.hand_over();
    }
    fn nav_capacity(&self, _n_imu: usize) -> usize {
        0
    }
}

/// The writing thread's queues of [`NavFileSink`].
#[derive(Default)]
struct MergeQueues {
    align: std::collections::VecDeque<AlignmentSolution>,
    nav: std::collections::VecDeque<NavSolution>,
    status: std::collections::VecDeque<FilterStatus>,
    align_over: bool,
    ended: bool,
}

impl MergeQueues {
    /// Writes every output whose place in the file is decided.
    fn write_decided<W: std::io::Write>(&mut self, w: &mut Writer<W>) -> Result<()> {
        loop {
            // An empty stream that can still grow hides its next head.
            let hidden = |empty: bool, over: bool| empty && !over;
            if hidden(self.align.is_empty(), self.align_over || self.ended)
                || hidden(self.nav.is_empty(), self.ended)
                || hidden(self.status.is_empty(), self.ended)
            {
                return Ok(());
            }
            let heads = [
                self.align.front().map(|s| s.t_ns),
                self.nav.front().map(|s| s.t_ns),
                self.status.front().map(|s| s.t_ns),
            ];
            match next_output(heads) {
                Some(OutStream::Align) => w.write(&self.align.pop_front().expect("head"))?,
                Some(OutStream::Nav) => w.write(&self.nav.pop_front().expect("head"))?,
                Some(OutStream::Status) => w.write(&self.status.pop_front().expect("head"))?,
                None => return Ok(()),
            }
        }
    }
}

/// Fails when a recording could not be read cleanly, naming what was lost.
pub fn report_read_problems(rec: &Recording) {
    for e in &rec.errors {
        eprintln!("ldvnav: warning: {e}");
    }
    for c in &rec.stats.unknown_channels {
        eprintln!("ldvnav: warning: {}: skipped {c}", rec.path);
    }
    let skipped = rec.stats.skipped();
    if skipped > 0 {
        eprintln!(
            "ldvnav: warning: {}: {skipped} messages skipped (unknown channel or bad payload)",
            rec.path
        );
    }
}

/// SIGTERM to a child process.
pub fn term(c: &Child) {
    let pid = rustix::process::Pid::from_child(c);
    let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
}

/// A child process of a benchmark that is stopped when dropped (SIGTERM, 5 s grace, then
/// SIGKILL), so an error's early return leaves no process behind. One already waited for is
/// left alone: its pid may belong to another process by then.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(Some(_))) {
            return;
        }
        term(&self.0);
        let t0 = std::time::Instant::now();
        while matches!(self.0.try_wait(), Ok(None))
            && t0.elapsed() < std::time::Duration::from_secs(5)
        {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ldvnav_fusion::Mode;
    use ldvnav_fusion::config::CalibrationFile;
    use ldvnav_sim::{Scenario, SimOptions};

    /// [`NavFileSink`] (written while navigating, on its own thread) gives the bytes of
    /// [`write_nav`] (written from the whole collected output at the end), in a mode with an
    /// alignment and status at the LDV rate, in `gnss-ins` (no alignment, status once per fix)
    /// and in `pure-sins` (no status at all); and the same counts.
    #[test]
    fn streamed_file_equals_the_file_written_at_the_end() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let scn = Scenario::load(root.join("config/scenarios/smoke.toml")).unwrap();
        let sheet = SensorFile::parse_str("smoke", SMOKE_SENSORS).unwrap();
        let (d, _) = simulate(&scn, SimOptions::default(), "smoke").unwrap();
        let dir = std::env::temp_dir().join(format!("ldvnav-sink-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let meta = std::collections::BTreeMap::from([("mode".to_string(), "x".to_string())]);
        let origin = ldvnav_record::DEFAULT_TIME_ORIGIN_UNIX_NS;
        for mode in [Mode::Ldv2d, Mode::GnssIns, Mode::PureSins] {
            let cfg = sheet.to_config(mode, scn.start.pos, &CalibrationFile::default());
            let opts = NavOptions {
                gps: &d.gps,
                smooth: false,
            };
            let whole = navigate_with(cfg, &d.imu, &d.ldv, opts).unwrap();
            assert!(!whole.nav.is_empty(), "{mode:?}");
            let (at_end, streamed) = (dir.join("end.mcap"), dir.join("streamed.mcap"));
            write_nav(&at_end, &whole, &meta, origin).unwrap();
            let mut sink = NavFileSink::start(&streamed, mode, &meta, origin).unwrap();
            let run = navigate_filtered(cfg, &d.imu, &d.ldv, opts, &mut sink).unwrap();
            let counts = sink.finish().unwrap();
            assert!(
                run.nav.is_empty() && run.status.is_empty(),
                "{mode:?} kept output"
            );
            let expect = NavCounts::of(&whole);
            assert_eq!(
                (counts.nav, counts.status, counts.imu_gap_solutions),
                (expect.nav, expect.status, expect.imu_gap_solutions),
                "{mode:?}"
            );
            assert_eq!(
                std::fs::read(&at_end).unwrap(),
                std::fs::read(&streamed).unwrap(),
                "{mode:?}: the streamed file differs"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
