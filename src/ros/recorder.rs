//! The hard-case recorder: a ring buffer of the node's inputs as they came off the wire and of its outputs, cut into
//! rosbag2 segments around the moments the planner was unsure (σ²_s over a threshold), the safety rule braked, or
//! the fail-safe braked a car that was driving; `~/snapshot` cuts one on request.
//!
//! Nothing here runs on the control path: the node hands over bytes and triggers with a non-blocking send (a full
//! queue drops and counts), one thread keeps the ring and the open segment, and another writes the bags, so a slow
//! disk holds up only the writer. A segment is written as `<name>.partial` and renamed when complete; a partial one
//! left by a killed node is removed at the next start.
use crate::bag::{BagError, BagWriter, OfferedQos};
use ros2_client::dds::rustdds::{self, RepresentationIdentifier};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The suffix of a segment being written.
pub const PARTIAL: &str = ".partial";

/// Messages the node may hand over before the recorder thread takes them; more are dropped and counted.
const QUEUE: usize = 4096;

/// What the disk bound does when the next segment would pass it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiskFull {
    /// Delete the oldest segments until the new one fits.
    DeleteOldest,
    /// Write nothing more, with an ERROR diagnostic.
    Stop,
}

impl DiskFull {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "delete_oldest" => Some(Self::DeleteOldest),
            "stop" => Some(Self::Stop),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct RecorderConfig {
    pub directory: PathBuf,
    pub pre_s: f64,
    pub post_s: f64,
    pub max_buffer_bytes: u64,
    pub max_disk_bytes: u64,
    pub sigma_threshold: f64,
    pub on_disk_full: DiskFull,
    /// The node's fully qualified name and its parameters, for each segment's metadata.
    pub node: String,
    pub parameters: BTreeMap<String, String>,
}

/// One recorded topic: its resolved name, its type (`pkg/msg/Type`) and the QoS it is offered with on playback.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    pub topic: String,
    pub msgtype: String,
    pub qos: OfferedQos,
}

/// Why a segment was cut.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum Cause {
    /// σ²_s above `recorder.sigma_threshold`.
    Sigma,
    /// The safety rule braked.
    SafetyRule,
    /// The fail-safe braked a driving car, for this fault (`inputs_stale`, `plan_stale`, `inference_failed`, ...).
    Failsafe(&'static str),
    /// `~/snapshot`.
    Service,
}

impl Cause {
    pub fn name(&self) -> String {
        match self {
            Cause::Sigma => "sigma".into(),
            Cause::SafetyRule => "safety_rule".into(),
            Cause::Failsafe(k) => format!("failsafe_{k}"),
            Cause::Service => "service".into(),
        }
    }
}

/// A message as the recorder keeps it: CDR with its encapsulation header, shared by the ring and any segment.
#[derive(Clone)]
struct Entry {
    channel: usize,
    t_ns: i64,
    cdr: Arc<Vec<u8>>,
}

enum Msg {
    Entry(Entry),
    /// A finished plan's σ²_s and whether the safety rule braked.
    Plan { t_ns: i64, sigma: f64, safety_brake: bool },
    Trigger { t_ns: i64, cause: Cause },
    /// `~/snapshot`: the reply gets the path of the segment once written, or why none was.
    Snapshot { t_ns: i64, reply: Sender<Result<PathBuf, String>> },
    /// Shutdown: close the open segment now; the reply goes once it is handed to the writer.
    Flush(Sender<()>),
}

/// Counters for the recorder's diagnostics status.
#[derive(Debug, Default)]
pub struct RecorderStats {
    pub buffer_bytes: AtomicU64,
    pub buffer_messages: AtomicU64,
    /// Messages the queue to the recorder thread had no room for.
    pub dropped_messages: AtomicU64,
    /// Segments the writer could not take (it was still writing two) or could not write.
    pub dropped_segments: AtomicU64,
    pub segments_written: AtomicU64,
    pub bytes_written: AtomicU64,
    pub segments_deleted: AtomicU64,
    pub partial_removed: AtomicU64,
    pub disk_bytes: AtomicU64,
    /// Recording stopped by the disk bound (`on_disk_full: stop`) or a write error.
    pub stopped: AtomicBool,
    pub open_segment: AtomicBool,
    pub last_segment: Mutex<String>,
    pub last_error: Mutex<String>,
    /// Segments handed to the writer and not yet written.
    pub writes_pending: AtomicU64,
    /// TEST ONLY (`test_only.fault_injection`): the writer sleeps this long (ms) halfway through its next segment.
    pub writer_stall_ms: AtomicU64,
}

/// The node's handle: cheap, non-blocking calls from any thread.
pub struct Recorder {
    tx: SyncSender<Msg>,
    pub stats: Arc<RecorderStats>,
    channels: Vec<Channel>,
    pub cfg: RecorderConfig,
}

impl Recorder {
    /// Clean up after a killed node, then start the recorder's two threads. `now_ns` is the node's clock.
    pub fn start(cfg: RecorderConfig, channels: Vec<Channel>, now_ns: impl Fn() -> i64 + Send + 'static) -> Result<Arc<Self>, BagError> {
        std::fs::create_dir_all(&cfg.directory).map_err(|source| BagError::Io { path: cfg.directory.display().to_string(), source })?;
        let stats = Arc::new(RecorderStats::default());
        for p in remove_partial(&cfg.directory) {
            log::warn!("recorder: removed {} (the node stopped while writing it)", p.display());
            stats.partial_removed.fetch_add(1, Relaxed);
        }
        stats.disk_bytes.store(segments(&cfg.directory).iter().map(|s| s.1).sum(), Relaxed);
        let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
        let (wtx, wrx) = std::sync::mpsc::sync_channel::<Segment>(2);
        let ring = Ring { cfg: cfg.clone(), stats: stats.clone(), entries: VecDeque::new(), bytes: 0, open: None, pending: None, cut_end: i64::MIN, writer: wtx };
        std::thread::Builder::new().name("recorder".into()).spawn(move || ring.run(rx, now_ns)).map_err(|source| BagError::Io { path: "recorder thread".into(), source })?;
        let writer = Writer { cfg: cfg.clone(), stats: stats.clone(), channels: channels.clone() };
        std::thread::Builder::new().name("recorder-writer".into()).spawn(move || writer.run(wrx)).map_err(|source| BagError::Io { path: "recorder writer thread".into(), source })?;
        Ok(Arc::new(Self { tx, stats, channels, cfg }))
    }

    /// The channel index of `topic`, for [`Recorder::record`].
    pub fn channel(&self, topic: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.topic == topic)
    }

    fn send(&self, m: Msg) {
        match self.tx.try_send(m) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.stats.dropped_messages.fetch_add(1, Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// A message on `channel` as it came: `cdr` starts with the 4-byte encapsulation header.
    pub fn record(&self, channel: usize, t_ns: i64, cdr: Vec<u8>) {
        if !self.stats.stopped.load(Relaxed) {
            self.send(Msg::Entry(Entry { channel, t_ns, cdr: Arc::new(cdr) }));
        }
    }

    /// A finished plan: σ²_s over the threshold or a safety-rule brake cuts a segment.
    pub fn plan(&self, t_ns: i64, sigma: f64, safety_brake: bool) {
        self.send(Msg::Plan { t_ns, sigma, safety_brake });
    }

    pub fn trigger(&self, t_ns: i64, cause: Cause) {
        self.send(Msg::Trigger { t_ns, cause });
    }

    /// At shutdown: write the open segment, cut short, and wait up to `timeout` for the writer to finish. Returns
    /// whether everything handed over was written in time.
    pub fn flush(&self, timeout: Duration) -> bool {
        let deadline = std::time::Instant::now() + timeout;
        let (reply, rx) = std::sync::mpsc::channel();
        let mut m = Msg::Flush(reply);
        loop {
            match self.tx.try_send(m) {
                Ok(()) => break,
                Err(TrySendError::Full(back)) if std::time::Instant::now() < deadline => {
                    m = back;
                    std::thread::sleep(Duration::from_millis(10));
                }
                Err(_) => return false,
            }
        }
        if rx.recv_timeout(deadline.saturating_duration_since(std::time::Instant::now())).is_err() {
            return false;
        }
        while self.stats.writes_pending.load(Relaxed) > 0 {
            if std::time::Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        true
    }

    /// Cut a segment now and wait (up to `timeout`) for its path.
    pub fn snapshot(&self, t_ns: i64, timeout: Duration) -> Result<PathBuf, String> {
        if self.stats.stopped.load(Relaxed) {
            return Err(format!("recording stopped: {}", self.stats.last_error.lock().map(|e| e.clone()).unwrap_or_default()));
        }
        let (reply, rx) = std::sync::mpsc::channel();
        self.tx.try_send(Msg::Snapshot { t_ns, reply }).map_err(|_| "the recorder's queue is full".to_string())?;
        rx.recv_timeout(timeout).map_err(|_| format!("no segment written within {:.1} s", timeout.as_secs_f64()))?
    }
}

/// The recorder's status for `/diagnostics`: level (0 OK, 1 WARN, 2 ERROR), message and values.
pub fn status(r: &Recorder) -> (u8, String, Vec<(String, String)>) {
    let s = &r.stats;
    let get = |a: &AtomicU64| a.load(Relaxed);
    let stopped = s.stopped.load(Relaxed);
    let err = s.last_error.lock().map(|e| e.clone()).unwrap_or_default();
    let (level, msg) = if stopped {
        (2, format!("recording stopped: {err}"))
    } else if get(&s.dropped_messages) > 0 || get(&s.dropped_segments) > 0 {
        (1, format!("recording; {} messages and {} segments dropped", get(&s.dropped_messages), get(&s.dropped_segments)))
    } else {
        (0, if s.open_segment.load(Relaxed) { "recording a segment".into() } else { "buffering".into() })
    };
    let mb = |b: u64| format!("{:.1}", b as f64 / 1e6);
    let values = vec![
        ("buffer_mb".into(), mb(get(&s.buffer_bytes))),
        ("buffer_fill_percent".into(), format!("{:.1}", 100.0 * get(&s.buffer_bytes) as f64 / r.cfg.max_buffer_bytes.max(1) as f64)),
        ("buffer_messages".into(), get(&s.buffer_messages).to_string()),
        ("segments_written".into(), get(&s.segments_written).to_string()),
        ("bytes_written_mb".into(), mb(get(&s.bytes_written))),
        ("disk_mb".into(), mb(get(&s.disk_bytes))),
        ("segments_deleted".into(), get(&s.segments_deleted).to_string()),
        ("dropped_messages".into(), get(&s.dropped_messages).to_string()),
        ("dropped_segments".into(), get(&s.dropped_segments).to_string()),
        ("partial_segments_removed".into(), get(&s.partial_removed).to_string()),
        ("last_segment".into(), s.last_segment.lock().map(|e| e.clone()).unwrap_or_default()),
        ("directory".into(), r.cfg.directory.display().to_string()),
    ];
    (level, msg, values)
}

/// A segment being cut: its window, causes and messages.
struct Segment {
    first_trigger_ns: i64,
    last_trigger_ns: i64,
    wall_start: std::time::SystemTime,
    causes: BTreeSet<Cause>,
    peak_sigma: f64,
    entries: Vec<Entry>,
    bytes: u64,
    replies: Vec<Sender<Result<PathBuf, String>>>,
    /// A `~/snapshot` ends the segment at its time plus `post_s`, so that its reply comes then; later triggers
    /// open the next segment.
    sealed: bool,
}

/// The recorder thread's state: the ring of the last `pre_s`, bounded by bytes, and the open segment.
struct Ring {
    cfg: RecorderConfig,
    stats: Arc<RecorderStats>,
    entries: VecDeque<Entry>,
    bytes: u64,
    open: Option<Segment>,
    /// A trigger that came while a sealed segment was still open: it opens the next one when that closes.
    pending: Option<(i64, Cause, Option<f64>)>,
    /// The end of the last segment cut at the buffer bound: the next one goes on from there, not from pre_s back.
    cut_end: i64,
    writer: SyncSender<Segment>,
}

impl Ring {
    fn run(mut self, rx: Receiver<Msg>, now_ns: impl Fn() -> i64) {
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(m) => self.take(m),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    self.close();
                    return;
                }
            }
            // A segment stays open while a new trigger's window (pre_s before it) could still overlap its end
            // (post_s after its last trigger); a sealed one ends at its snapshot's post_s.
            let now = now_ns();
            let (pre, post) = (secs_ns(self.cfg.pre_s), secs_ns(self.cfg.post_s));
            if self.open.as_ref().is_some_and(|s| now > s.last_trigger_ns + post + if s.sealed { 0 } else { pre }) {
                self.close();
            }
            self.trim(now);
        }
    }

    fn take(&mut self, m: Msg) {
        match m {
            Msg::Entry(e) => {
                let n = e.cdr.len() as u64;
                if let Some(s) = &mut self.open {
                    s.entries.push(e.clone());
                    s.bytes += n;
                }
                self.entries.push_back(e);
                self.bytes += n;
                // A segment is bounded by the buffer too: one that fills it is written and the next trigger opens
                // another.
                if self.open.as_ref().is_some_and(|s| s.bytes > self.cfg.max_buffer_bytes) {
                    self.cut_end = self.entries.back().map_or(i64::MIN, |e| e.t_ns);
                    self.close();
                }
            }
            Msg::Plan { t_ns, sigma, safety_brake } => {
                if let Some(s) = &mut self.open {
                    s.peak_sigma = s.peak_sigma.max(sigma);
                }
                if sigma > self.cfg.sigma_threshold {
                    self.trigger(t_ns, Cause::Sigma, Some(sigma));
                }
                if safety_brake {
                    self.trigger(t_ns, Cause::SafetyRule, Some(sigma));
                }
            }
            Msg::Trigger { t_ns, cause } => self.trigger(t_ns, cause, None),
            Msg::Flush(reply) => {
                self.close();
                let _ = reply.send(());
            }
            Msg::Snapshot { t_ns, reply } => {
                if self.open.as_ref().is_some_and(|s| s.sealed) {
                    self.close();
                }
                self.trigger(t_ns, Cause::Service, None);
                match &mut self.open {
                    Some(s) => {
                        s.replies.push(reply);
                        s.sealed = true;
                    }
                    None => drop(reply.send(Err("recording stopped".into()))),
                }
            }
        }
    }

    /// Open a segment from `pre_s` before `t_ns`, or extend the open one to `post_s` after it.
    fn trigger(&mut self, t_ns: i64, cause: Cause, sigma: Option<f64>) {
        if self.stats.stopped.load(Relaxed) {
            return;
        }
        if let Some(s) = self.open.as_mut().filter(|s| s.sealed) {
            s.causes.insert(cause.clone());
            if let Some(v) = sigma {
                s.peak_sigma = s.peak_sigma.max(v);
            }
            if t_ns > s.last_trigger_ns {
                self.pending.get_or_insert((t_ns, cause, sigma));
            }
            return;
        }
        let s = self.open.get_or_insert_with(|| {
            let from = t_ns - secs_ns(self.cfg.pre_s);
            let entries: Vec<Entry> = self.entries.iter().filter(|e| e.t_ns >= from && e.t_ns > self.cut_end).cloned().collect();
            let bytes = entries.iter().map(|e| e.cdr.len() as u64).sum();
            Segment { first_trigger_ns: t_ns, last_trigger_ns: t_ns, wall_start: std::time::SystemTime::now(), causes: BTreeSet::new(), peak_sigma: f64::NAN, entries, bytes, replies: vec![], sealed: false }
        });
        s.last_trigger_ns = s.last_trigger_ns.max(t_ns);
        s.causes.insert(cause);
        if let Some(v) = sigma {
            s.peak_sigma = s.peak_sigma.max(v);
        }
        self.stats.open_segment.store(true, Relaxed);
    }

    fn close(&mut self) {
        let Some(mut s) = self.open.take() else { return };
        // A segment holds what came until it closed; its window ends post_s after its last trigger.
        self.stats.open_segment.store(false, Relaxed);
        let end = s.last_trigger_ns + secs_ns(self.cfg.post_s);
        s.entries.retain(|e| e.t_ns <= end);
        self.stats.writes_pending.fetch_add(1, Relaxed);
        match self.writer.try_send(s) {
            Ok(()) => {}
            Err(TrySendError::Full(s) | TrySendError::Disconnected(s)) => {
                self.stats.writes_pending.fetch_sub(1, Relaxed);
                self.stats.dropped_segments.fetch_add(1, Relaxed);
                for r in s.replies {
                    let _ = r.send(Err("the writer is still busy with earlier segments".into()));
                }
            }
        }
        if let Some((t, cause, sigma)) = self.pending.take() {
            self.trigger(t, cause, sigma);
        }
    }

    /// Drop what no segment can need any more (older than `pre_s`, and `post_s` for a trigger waiting on a sealed
    /// segment, with a second's slack for a trigger that comes late) and what the byte bound has no room for.
    fn trim(&mut self, now: i64) {
        let keep_from = now - secs_ns(self.cfg.pre_s + self.cfg.post_s + 1.0);
        while let Some(e) = self.entries.front() {
            if e.t_ns >= keep_from && self.bytes <= self.cfg.max_buffer_bytes {
                break;
            }
            self.bytes -= e.cdr.len() as u64;
            self.entries.pop_front();
        }
        self.stats.buffer_bytes.store(self.bytes, Relaxed);
        self.stats.buffer_messages.store(self.entries.len() as u64, Relaxed);
    }
}

fn secs_ns(s: f64) -> i64 {
    (s * 1e9) as i64
}

/// The writer thread: each segment as a rosbag2 bag under the disk bound.
struct Writer {
    cfg: RecorderConfig,
    stats: Arc<RecorderStats>,
    channels: Vec<Channel>,
}

impl Writer {
    fn run(self, rx: Receiver<Segment>) {
        while let Ok(mut s) = rx.recv() {
            let replies = std::mem::take(&mut s.replies);
            let r = self.write(s);
            match &r {
                Ok(p) => {
                    log::info!("recorder: wrote {}", p.display());
                    if let Ok(mut l) = self.stats.last_segment.lock() {
                        *l = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    }
                }
                Err(e) => {
                    log::error!("recorder: {e}");
                    self.stats.dropped_segments.fetch_add(1, Relaxed);
                    if let Ok(mut l) = self.stats.last_error.lock() {
                        *l = e.clone();
                    }
                }
            }
            self.stats.writes_pending.fetch_sub(1, Relaxed);
            for reply in replies {
                let _ = reply.send(r.clone());
            }
        }
    }

    fn write(&self, s: Segment) -> Result<PathBuf, String> {
        if self.stats.stopped.load(Relaxed) {
            return Err("recording stopped by the disk bound".into());
        }
        let causes: Vec<String> = s.causes.iter().map(Cause::name).collect();
        let name = format!("{}_{}", utc_name(s.wall_start), causes.join("+"));
        if !self.make_room(s.bytes) {
            return Err(format!("{name}: {:.1} MB would pass recorder.max_disk_mb", s.bytes as f64 / 1e6));
        }
        let partial = self.cfg.directory.join(format!("{name}{PARTIAL}"));
        let done = self.cfg.directory.join(&name);
        self.write_bag(&s, &partial, &name, &causes).map_err(|e| {
            let _ = std::fs::remove_dir_all(&partial);
            format!("{name}: {e}")
        })?;
        std::fs::rename(&partial, &done).map_err(|e| format!("{name}: {e}"))?;
        let size = dir_bytes(&done);
        self.stats.segments_written.fetch_add(1, Relaxed);
        self.stats.bytes_written.fetch_add(size, Relaxed);
        self.stats.disk_bytes.fetch_add(size, Relaxed);
        Ok(done)
    }

    fn write_bag(&self, s: &Segment, dir: &Path, name: &str, causes: &[String]) -> Result<(), BagError> {
        // The bag directory's name is the segment's; the partial suffix is on the directory only until the rename.
        std::fs::create_dir_all(dir).map_err(|source| BagError::Io { path: dir.display().to_string(), source })?;
        let mut w = BagWriter::create_named(dir, name)?;
        let mut used: Vec<bool> = vec![false; self.channels.len()];
        for e in &s.entries {
            used[e.channel] = true;
        }
        for (c, _) in self.channels.iter().zip(&used).filter(|(_, u)| **u) {
            w.add_topic(&c.topic, &c.msgtype, c.qos)?;
        }
        for (i, e) in s.entries.iter().enumerate() {
            if i == s.entries.len() / 2 {
                let ms = self.stats.writer_stall_ms.swap(0, Relaxed);
                if ms > 0 {
                    log::warn!("TEST ONLY: the recorder's writer stalls {ms} ms");
                    std::thread::sleep(Duration::from_millis(ms));
                }
            }
            w.write_cdr(&self.channels[e.channel].topic, e.t_ns.max(0) as u64, &e.cdr)?;
        }
        // The peak over the segment's own σ²_s messages, from before the first trigger on, and any trigger's.
        let sigma: Vec<usize> = self.channels.iter().enumerate().filter(|(_, c)| c.topic.ends_with("/speed_variance") && c.msgtype == "std_msgs/msg/Float32").map(|(i, _)| i).collect();
        let peak = s.entries.iter().filter(|e| sigma.contains(&e.channel)).filter_map(|e| crate::bag::from_cdr::<crate::ros::msgs::Float32>(&e.cdr).ok()).fold(s.peak_sigma, |m, v| m.max(v.data as f64));
        let ns = |t: i64| t.to_string();
        w.metadata(
            "endfuser_recorder",
            BTreeMap::from([
                ("causes".into(), causes.join(",")),
                ("peak_speed_variance".into(), if peak.is_nan() { String::new() } else { format!("{peak:.6}") }),
                ("first_trigger_ns".into(), ns(s.first_trigger_ns)),
                ("last_trigger_ns".into(), ns(s.last_trigger_ns)),
                ("pre_seconds".into(), self.cfg.pre_s.to_string()),
                ("post_seconds".into(), self.cfg.post_s.to_string()),
                ("sigma_threshold".into(), self.cfg.sigma_threshold.to_string()),
                ("node".into(), self.cfg.node.clone()),
            ]),
        )?;
        w.metadata("endfuser_parameters", self.cfg.parameters.clone())?;
        w.finish()?;
        Ok(())
    }

    /// Make room for `bytes` under the disk bound: delete the oldest segments, or stop recording.
    fn make_room(&self, bytes: u64) -> bool {
        let max = self.cfg.max_disk_bytes;
        let mut segs = segments(&self.cfg.directory);
        let mut total: u64 = segs.iter().map(|s| s.1).sum();
        if total + bytes <= max {
            return true;
        }
        if self.cfg.on_disk_full == DiskFull::Stop || bytes > max {
            self.stats.stopped.store(self.cfg.on_disk_full == DiskFull::Stop, Relaxed);
            if let Ok(mut l) = self.stats.last_error.lock() {
                *l = format!("recorder.max_disk_mb ({} MB) reached in {}", max / 1_000_000, self.cfg.directory.display());
            }
            return false;
        }
        segs.sort();
        for (p, n) in segs {
            if total + bytes <= max {
                break;
            }
            if std::fs::remove_dir_all(&p).is_ok() {
                log::warn!("recorder: deleted {} for room under recorder.max_disk_mb", p.display());
                total -= n;
                self.stats.segments_deleted.fetch_add(1, Relaxed);
            }
        }
        self.stats.disk_bytes.store(total, Relaxed);
        total + bytes <= max
    }
}

/// The completed segments in `dir` (directories with a `metadata.yaml`), with their sizes; names sort by time.
pub fn segments(dir: &Path) -> Vec<(PathBuf, u64)> {
    let Ok(rd) = std::fs::read_dir(dir) else { return vec![] };
    let mut out: Vec<(PathBuf, u64)> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && !p.to_string_lossy().ends_with(PARTIAL) && p.join("metadata.yaml").is_file())
        .map(|p| {
            let n = dir_bytes(&p);
            (p, n)
        })
        .collect();
    out.sort();
    out
}

/// Remove the segments a killed node left half-written; returns what was removed.
fn remove_partial(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else { return vec![] };
    rd.flatten().map(|e| e.path()).filter(|p| p.is_dir() && p.to_string_lossy().ends_with(PARTIAL)).filter(|p| std::fs::remove_dir_all(p).is_ok()).collect()
}

fn dir_bytes(p: &Path) -> u64 {
    std::fs::read_dir(p).map(|rd| rd.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum()).unwrap_or(0)
}

/// `YYYYMMDDTHHMMSS.mmmZ` (UTC) for a segment's name.
fn utc_name(t: std::time::SystemTime) -> String {
    let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let (secs, ms) = (d.as_secs() as i64, d.subsec_millis());
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}{month:02}{day:02}T{:02}{:02}{:02}.{ms:03}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// The topics the recorder keeps: every input as it came, and the outputs a hard case is judged by.
pub const RECORDED_INPUTS: &[&str] = &["camera", "lidar", "target_point", "route", "speed", "odometry", "command", "clock", "tf", "tf_static"];
pub const RECORDED_OUTPUTS: &[&str] = &["candidates", "control", "cmd_vel", "speed_variance", "diagnostics"];

/// The QoS a recorded topic is offered with on playback: what the node's own endpoint on it asks for.
pub fn offered_qos(k: super::topics::QosKind) -> OfferedQos {
    use super::topics::QosKind::*;
    match k {
        Sensor => OfferedQos { reliable: false, transient_local: false, depth: 5 },
        Control => OfferedQos { reliable: true, transient_local: false, depth: 1 },
        Reliable(n) => OfferedQos { reliable: true, transient_local: false, depth: n },
        Latched => OfferedQos::LATCHED,
        LatchedDepth(n) => OfferedQos { reliable: true, transient_local: true, depth: n },
        Rosout => OfferedQos { reliable: true, transient_local: true, depth: 1000 },
        ParameterEvents => OfferedQos { reliable: true, transient_local: false, depth: 1000 },
    }
}

/// The node's side of the recorder: its outputs go in, serialized as they are published, stamped by its clock.
pub(super) struct Taps {
    pub(super) rec: Arc<Recorder>,
    pub(super) clock: Arc<super::clock::NodeClock>,
    outputs: BTreeMap<&'static str, usize>,
}

impl Taps {
    /// `channels`: (topic key, channel) for every recorded topic; the output keys among them take published messages.
    pub(super) fn new(rec: Arc<Recorder>, clock: Arc<super::clock::NodeClock>, keys: &[(&'static str, usize)]) -> Self {
        let outputs = keys.iter().filter(|(k, _)| RECORDED_OUTPUTS.contains(k)).copied().collect();
        Self { rec, clock, outputs }
    }

    /// Record an output message of topic `key`.
    pub(super) fn out<T: serde::Serialize>(&self, key: &str, msg: &T) {
        if let (Some(&ch), Ok(cdr)) = (self.outputs.get(key), crate::bag::to_cdr(msg)) {
            self.rec.record(ch, self.clock.nanos(), cdr);
        }
    }

    pub(super) fn now_ns(&self) -> i64 {
        self.clock.nanos()
    }
}

/// A sample's serialized payload with its CDR encapsulation header put back: the bytes as sent, for the ring.
pub struct Wire(pub Vec<u8>);

impl super::services::FromPayload for Wire {
    fn from_payload(input: &[u8], encoding: RepresentationIdentifier) -> Self {
        let mut v = Vec::with_capacity(input.len() + 4);
        v.extend_from_slice(&encoding.to_bytes());
        v.extend_from_slice(&[0, 0]);
        v.extend_from_slice(input);
        Wire(v)
    }
}

/// A second reader on an input topic, with the node's QoS, that hands each sample's bytes to the recorder at its
/// receive time. It runs on the DDS runtime beside the node's own subscription and never touches its state.
pub(super) fn spawn_input_tap(dp: &rustdds::DomainParticipant, topic: &rustdds::Topic, qos: &rustdds::QosPolicies, taps: Arc<Taps>, channel: usize) -> Result<(), rustdds::dds::CreateError> {
    use futures::StreamExt;
    let reader = dp.create_subscriber(qos)?.create_datareader_no_key::<Wire, super::services::BytesAdapter<Wire>>(topic, Some(qos.clone()))?;
    tokio::spawn(async move {
        let mut st = std::pin::pin!(reader.async_sample_stream());
        while let Some(r) = st.next().await {
            if let Ok(sample) = r {
                let Wire(bytes) = sample.into_value();
                taps.rec.record(channel, taps.now_ns(), bytes);
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_names_are_civil_dates() {
        let t = |s: u64| std::time::UNIX_EPOCH + Duration::from_millis(s);
        assert_eq!(utc_name(t(0)), "19700101T000000.000Z");
        // 2026-12-25 10:56:08.123 UTC
        assert_eq!(utc_name(t(1_798_196_168_123)), "20261225T105608.123Z");
        // 2024-02-29 23:59:59.999 UTC (a leap day)
        assert_eq!(utc_name(t(1_709_251_199_999)), "20240229T235959.999Z");
    }

    fn cfg(dir: &Path) -> RecorderConfig {
        RecorderConfig {
            directory: dir.into(),
            pre_s: 1.0,
            post_s: 0.5,
            max_buffer_bytes: 1 << 20,
            max_disk_bytes: 1 << 30,
            sigma_threshold: 0.5,
            on_disk_full: DiskFull::DeleteOldest,
            node: "/endfuser".into(),
            parameters: BTreeMap::from([("seed".into(), "0".into())]),
        }
    }

    fn speed_channel() -> Vec<Channel> {
        vec![Channel { topic: "/speed".into(), msgtype: "std_msgs/msg/Float32".into(), qos: OfferedQos::RELIABLE }]
    }

    /// A test clock the test moves by hand.
    fn clock() -> (Arc<std::sync::atomic::AtomicI64>, impl Fn() -> i64 + Send + 'static) {
        let c = Arc::new(std::sync::atomic::AtomicI64::new(0));
        let c2 = c.clone();
        (c, move || c2.load(Relaxed))
    }

    fn float(v: f32) -> Vec<u8> {
        crate::bag::to_cdr(&crate::ros::msgs::Float32 { data: v }).unwrap()
    }

    fn read(p: &Path) -> (Vec<(u64, f32)>, BTreeMap<String, BTreeMap<String, String>>) {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let bytes = std::fs::read(p.join(format!("{name}.mcap"))).unwrap();
        let msgs = mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).map(|m| (m.log_time, crate::bag::from_cdr::<crate::ros::msgs::Float32>(&m.data).unwrap().data)).collect();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let meta = summary.metadata_indexes.iter().map(|i| mcap::read::metadata(&bytes, i).unwrap()).map(|m| (m.name, m.metadata)).collect();
        (msgs, meta)
    }

    #[test]
    fn a_trigger_cuts_pre_and_post_seconds_and_overlapping_triggers_merge() {
        let dir = tempfile::tempdir().unwrap();
        let (t, now) = clock();
        let r = Recorder::start(cfg(dir.path()), speed_channel(), now).unwrap();
        // A message every 100 ms from 0 to 5 s; σ²_s over the threshold at 2.0 s and 2.3 s (one segment), and a
        // snapshot at 4.0 s (another).
        let (tx, rx) = std::sync::mpsc::channel();
        for i in 0..=50 {
            let ns = i * 100_000_000;
            t.store(ns, Relaxed);
            r.record(0, ns, float(i as f32));
            if i == 20 || i == 23 {
                r.plan(ns, 0.9, false);
            }
            r.plan(ns, 0.1, i == 23);
            if i == 40 {
                let r2 = r.clone();
                let tx = tx.clone();
                std::thread::spawn(move || tx.send(r2.snapshot(ns, Duration::from_secs(10))).unwrap());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        t.store(10_000_000_000, Relaxed);
        let snap = rx.recv_timeout(Duration::from_secs(10)).unwrap().unwrap();
        let segs = segments(dir.path());
        assert_eq!(segs.len(), 2, "{segs:?}");
        let (first, meta) = read(&segs[0].0);
        assert!(segs[0].0.to_string_lossy().ends_with("_sigma+safety_rule"), "{:?}", segs[0].0);
        // From 1 s before the first trigger (2.0 s) to 0.5 s after the last (2.3 s).
        assert_eq!(first.first().unwrap().0, 1_000_000_000);
        assert_eq!(first.last().unwrap().0, 2_800_000_000);
        assert_eq!(first.len(), 19);
        assert!(first.iter().all(|(t, v)| (*v as u64) * 100_000_000 == *t), "payloads as recorded");
        assert_eq!(meta["endfuser_recorder"]["causes"], "sigma,safety_rule");
        assert_eq!(meta["endfuser_recorder"]["peak_speed_variance"], "0.900000");
        assert_eq!(meta["endfuser_parameters"]["seed"], "0");
        assert_eq!(snap, segs[1].0);
        let (second, _) = read(&segs[1].0);
        assert_eq!((second.first().unwrap().0, second.last().unwrap().0), (3_000_000_000, 4_500_000_000));
        assert!(std::fs::read_to_string(segs[1].0.join("metadata.yaml")).unwrap().contains("message_count: 16"));
    }

    #[test]
    fn a_snapshot_ends_its_segment_post_seconds_after_the_call_whatever_triggers_follow() {
        let dir = tempfile::tempdir().unwrap();
        let (t, now) = clock();
        let r = Recorder::start(cfg(dir.path()), speed_channel(), now).unwrap();
        // σ²_s over the threshold on every frame from 0 to 6 s; a snapshot at 2 s.
        let (tx, rx) = std::sync::mpsc::channel();
        for i in 0..=60 {
            let ns = i * 100_000_000;
            t.store(ns, Relaxed);
            r.record(0, ns, float(i as f32));
            r.plan(ns, 0.9, false);
            if i == 20 {
                let (r2, tx) = (r.clone(), tx.clone());
                std::thread::spawn(move || tx.send(r2.snapshot(ns, Duration::from_secs(10))).unwrap());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let snap = rx.recv_timeout(Duration::from_secs(10)).unwrap().unwrap();
        let (msgs, meta) = read(&snap);
        // From the first trigger (0 s; nothing before it) to 0.5 s after the snapshot.
        assert_eq!((msgs.first().unwrap().0, msgs.last().unwrap().0), (0, 2_500_000_000));
        assert_eq!(meta["endfuser_recorder"]["causes"], "sigma,service");
        t.store(20_000_000_000, Relaxed);
        // The triggers after it went on in a segment of their own, from pre_s before the first of them.
        wait_for(|| segments(dir.path()).len() == 2);
        let (next, _) = read(&segments(dir.path())[1].0);
        assert!(next.first().unwrap().0 <= 1_600_000_000 && next.last().unwrap().0 == 6_000_000_000, "{:?}", (next.first(), next.last()));
    }

    #[test]
    fn a_segment_cut_at_the_buffer_bound_is_continued_not_repeated() {
        let dir = tempfile::tempdir().unwrap();
        let (t, now) = clock();
        // 10 kB messages every 100 ms, a 100 kB buffer: a segment is cut about every second of triggers.
        let r = Recorder::start(RecorderConfig { max_buffer_bytes: 100_000, ..cfg(dir.path()) }, speed_channel(), now).unwrap();
        let big = |i: i64| vec![0u8, 1, 0, 0].into_iter().chain(std::iter::repeat(i as u8).take(10_000)).collect::<Vec<u8>>();
        for i in 0..=40 {
            let ns = i * 100_000_000;
            t.store(ns, Relaxed);
            r.record(0, ns, big(i));
            if i >= 10 {
                r.plan(ns, 0.9, false);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        t.store(20_000_000_000, Relaxed);
        wait_for(|| !r.stats.open_segment.load(Relaxed) && r.stats.segments_written.load(Relaxed) >= 3);
        std::thread::sleep(Duration::from_millis(300));
        let mut times = vec![];
        for (p, _) in segments(dir.path()) {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let bytes = std::fs::read(p.join(format!("{name}.mcap"))).unwrap();
            times.extend(mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap().log_time));
        }
        // Each message once, from the oldest the buffer still held at the first trigger (1 s; nine messages of 10 kB
        // fit in 100 kB, so 0.2 s rather than pre_s before) to the last.
        let want: Vec<u64> = (2..=40).map(|i| i * 100_000_000).collect();
        assert_eq!(times, want);
    }

    #[test]
    fn a_flush_writes_the_open_segment_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let (t, now) = clock();
        let r = Recorder::start(cfg(dir.path()), speed_channel(), now).unwrap();
        for i in 0..10 {
            t.store(i * 100_000_000, Relaxed);
            r.record(0, i * 100_000_000, float(i as f32));
        }
        r.trigger(900_000_000, Cause::Failsafe("inputs_stale"));
        assert!(r.flush(Duration::from_secs(5)));
        let segs = segments(dir.path());
        assert_eq!(segs.len(), 1);
        assert!(segs[0].0.to_string_lossy().ends_with("_failsafe_inputs_stale"));
        assert_eq!(read(&segs[0].0).0.len(), 10);
    }

    fn wait_for(f: impl Fn() -> bool) {
        let t0 = std::time::Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(10), "timed out");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn the_disk_bound_deletes_the_oldest_or_stops() {
        for policy in [DiskFull::DeleteOldest, DiskFull::Stop] {
            let dir = tempfile::tempdir().unwrap();
            // Two old segments of ~100 kB, then a bound that leaves room for only one more.
            for name in ["20000101T000000.000Z_sigma", "20000101T000001.000Z_sigma"] {
                std::fs::create_dir_all(dir.path().join(name)).unwrap();
                std::fs::write(dir.path().join(name).join("metadata.yaml"), "x").unwrap();
                std::fs::write(dir.path().join(name).join(format!("{name}.mcap")), vec![0u8; 100_000]).unwrap();
            }
            std::fs::create_dir_all(dir.path().join(format!("x{PARTIAL}"))).unwrap();
            let (t, now) = clock();
            let r = Recorder::start(RecorderConfig { max_disk_bytes: 250_000, on_disk_full: policy, ..cfg(dir.path()) }, speed_channel(), now).unwrap();
            assert_eq!(r.stats.partial_removed.load(Relaxed), 1);
            assert!(!dir.path().join(format!("x{PARTIAL}")).exists());
            for i in 0..20 {
                r.record(0, i * 50_000_000, vec![0, 1, 0, 0].into_iter().chain(std::iter::repeat(0u8).take(4000)).collect());
            }
            t.store(1_000_000_000, Relaxed);
            let t2 = t.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(300));
                t2.store(5_000_000_000, Relaxed);
            });
            let got = r.snapshot(1_000_000_000, Duration::from_secs(10));
            let names: Vec<String> = segments(dir.path()).iter().map(|s| s.0.file_name().unwrap().to_string_lossy().into_owned()).collect();
            match policy {
                DiskFull::DeleteOldest => {
                    let p = got.unwrap();
                    assert_eq!(names.len(), 2, "{names:?}");
                    assert_eq!(names[0], "20000101T000001.000Z_sigma");
                    assert_eq!(p.file_name().unwrap().to_string_lossy(), names[1]);
                    assert_eq!(r.stats.segments_deleted.load(Relaxed), 1);
                }
                DiskFull::Stop => {
                    assert!(got.unwrap_err().contains("max_disk_mb"));
                    assert_eq!(names.len(), 2);
                    assert!(r.stats.stopped.load(Relaxed));
                    assert_eq!(status(&r).0, 2);
                    assert!(r.snapshot(2_000_000_000, Duration::from_secs(1)).unwrap_err().contains("stopped"));
                }
            }
        }
    }
}
