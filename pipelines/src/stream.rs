//! A [`FrameSource`] of episodes streamed over TCP as Arrow IPC (`[source] kind = "stream"`),
//! and the client that streams a task's expert episodes to one (`wksp collect --stream-to`).
//!
//! # Protocol
//! A sender connects to the listening address and writes one Arrow IPC stream (the streaming
//! format: a schema message, record batches, the end-of-stream marker) of frames in the
//! pipeline's frame schema: the task's columns, by name, each in its in-memory type or in the
//! stored form a dataset's data files hold ([`wksp_operators::dataset::stored`]), so a
//! dataset's Parquet rows can be sent as they are (`examples/stream_sender.py`). A sender's
//! episodes follow each other in increasing `episode_index`, each whole before the next; an
//! episode is complete when the sender's next batch is of a later episode, or when its stream
//! ends with the end-of-stream marker. An episode index comes from one sender only.
//!
//! Frames go into the dataflow as they arrive: frame-level stages emit before the episode ends.
//! Each sender is a lane of the dataflow ([`FrameSource::lanes`]), so the output is in episode
//! order and equals the offline run over the same episodes.
//!
//! # Failures
//! A stream whose schema differs, whose episodes go backwards or repeat another sender's, or
//! that breaks off (closed without the end-of-stream marker, a message that does not decode)
//! loses the episode in progress: it never reaches the output ([`FrameSource::abandoned`]), and
//! a one-line error names the sender and the episode (on stderr, and in
//! [`StreamSource::failures`]). The sender's complete episodes are kept.
//!
//! # Ending and bounds
//! The source ends once `senders` streams have ended, or when [`stop_streams`] is called
//! (Ctrl-C) or the dataflow fails: episodes in progress are then abandoned (a sender's last
//! episode is in progress until its next batch or its end-of-stream marker arrives), and the
//! output closes as an offline run would. Each worker takes items from a channel of [`QUEUE`]
//! items; a reader finding it full stops reading its socket, so TCP's flow control stalls the
//! sender. That bounds what waits to enter the dataflow. Inside it, episodes wait for the
//! output in episode order, so what a fast sender finishes ahead of a slow one is held until
//! the slow one passes it; each sender's lane is therefore gated too: a lane starts episode E
//! only while E is below every other open lane's position plus the window, where a lane's
//! position is the episode it is in, or was in last. The window is [`LANE_WINDOW`] of a
//! sender's own episodes by default ([`StreamSource::lane_window`], `lane_window` in the
//! source's config; 0 turns the gate off), so `senders` times as many episode indices, since
//! senders usually interleave theirs. Until then its reader stops reading and TCP stalls that
//! sender, so the slow sender is never starved: the lane at the lowest position is never held.
//! A lane counts from the moment its sender connects (at the first episode the output lacks
//! until its own first episode arrives: a connected sender that sends nothing holds the others,
//! as it holds the output) until its stream ends; senders that have not connected yet are not
//! waited for. Episodes a resumed output already holds are read and dropped without waiting.

use std::collections::{BTreeSet, HashMap};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::Duration;

use arrow::array::RecordBatch;
use arrow::buffer::Buffer;
use arrow::datatypes::SchemaRef;
use arrow::ipc::reader::StreamDecoder;
use arrow::ipc::writer::StreamWriter;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use wksp_operators::core::batch;
use wksp_operators::core::dataflow::{FrameSource, LaneItem, SourceItem};
use wksp_operators::dataset::stored;
use wksp_operators::{Error, Result};

/// How long a sender tries to connect to a run that refuses connections (still starting).
pub const CONNECT_PATIENCE: Duration = Duration::from_secs(10);

/// Items a worker's channel holds before readers wait.
pub const QUEUE: usize = 64;

/// A sender's own episodes it may run ahead of the slowest open sender, by default (module
/// docs).
pub const LANE_WINDOW: usize = 8;

/// Set by [`stop_streams`]: every stream source of the process then ends.
static STOP: AtomicBool = AtomicBool::new(false);

/// Ends every stream source of this process (the CLI calls it on Ctrl-C).
pub fn stop_streams() {
    STOP.store(true, Ordering::SeqCst);
}

/// Episodes streamed by `senders` TCP clients; see the module docs.
pub struct StreamSource {
    schema: SchemaRef,
    address: SocketAddr,
    senders: usize,
    listener: Mutex<Option<TcpListener>>,
    /// Each worker's receiver, made on the first call of `items`.
    receivers: OnceLock<Vec<Mutex<Option<Receiver<SourceItem>>>>>,
    shared: Arc<Shared>,
}

#[derive(Default)]
struct Shared {
    /// Which sender each episode came from.
    claimed: Mutex<HashMap<i64, String>>,
    abandoned: Mutex<BTreeSet<i64>>,
    failures: Mutex<Vec<String>>,
    /// Episodes an interrupted run already wrote: read and dropped.
    skip: Mutex<BTreeSet<i64>>,
    /// Set when the dataflow failed ([`FrameSource::cancel`]): every reader stops.
    cancelled: AtomicBool,
    /// Each open lane's position (module docs), and the window it is held to.
    lanes: Mutex<HashMap<usize, i64>>,
    moved: Condvar,
    window: AtomicI64,
}

impl Shared {
    /// Whether readers should stop: Ctrl-C, or the dataflow failed.
    fn stopping(&self) -> bool {
        STOP.load(Ordering::SeqCst) || self.cancelled.load(Ordering::SeqCst)
    }

    /// Moves `lane` to `position` and wakes the lanes waiting on it.
    fn move_lane(&self, lane: usize, position: Option<i64>) {
        if let Ok(mut lanes) = self.lanes.lock() {
            match position {
                Some(p) => lanes.insert(lane, p),
                None => lanes.remove(&lane),
            };
        }
        self.moved.notify_all();
    }

    /// Where a lane starts: the first episode the output does not hold yet.
    fn start_position(&self) -> i64 {
        self.skip.lock().ok().and_then(|s| s.last().map(|last| last + 1)).unwrap_or(0)
    }

    /// Waits until `lane`'s `episode` is within the window (in episode indices) of every other
    /// open lane's position; false when the source stops meanwhile. A window of 0 waits for
    /// nothing.
    fn wait_for_window(&self, lane: usize, episode: i64) -> bool {
        let window = self.window.load(Ordering::SeqCst);
        if window == 0 {
            return !self.stopping();
        }
        let Ok(mut lanes) = self.lanes.lock() else { return false };
        loop {
            if self.stopping() {
                return false;
            }
            let slowest = lanes.iter().filter(|(l, _)| **l != lane).map(|(_, p)| *p).min();
            if slowest.is_none_or(|slowest| episode < slowest.saturating_add(window)) {
                return true;
            }
            // Timed, so that a stop is seen without a notification.
            lanes = match self.moved.wait_timeout(lanes, Duration::from_millis(50)) {
                Ok((lanes, _)) => lanes,
                Err(_) => return false,
            };
        }
    }

    fn fail(&self, line: String) {
        eprintln!("error: {line}");
        if let Ok(mut f) = self.failures.lock() {
            f.push(line);
        }
    }
}

impl StreamSource {
    /// Listens on `address` (`127.0.0.1:0` picks a free port: see [`Self::address`]) for
    /// `senders` streams of `schema` frames.
    pub fn bind(address: &str, schema: SchemaRef, senders: usize) -> Result<Self> {
        if senders == 0 {
            return Err(Error::Config("a stream source needs senders >= 1".into()));
        }
        let listener = TcpListener::bind(address).map_err(|e| Error::Config(format!("stream source: cannot listen on {address}: {e}")))?;
        let address = listener.local_addr().map_err(|e| Error::Config(format!("stream source on {address}: {e}")))?;
        let shared = Arc::new(Shared { window: AtomicI64::new(LANE_WINDOW.saturating_mul(senders) as i64), ..Shared::default() });
        Ok(Self { schema, address, senders, listener: Mutex::new(Some(listener)), receivers: OnceLock::new(), shared })
    }

    /// A sender's own episodes it may run ahead of the slowest open sender (default
    /// [`LANE_WINDOW`]; 0: no gate; module docs).
    pub fn lane_window(self, episodes: usize) -> Self {
        let indices = (episodes as i64).saturating_mul(self.senders as i64);
        self.shared.window.store(indices, Ordering::SeqCst);
        self
    }

    /// The address it listens on.
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Drops the frames of `episodes` (those an interrupted run already wrote) as they arrive.
    pub fn skipping(&self, episodes: impl IntoIterator<Item = i64>) {
        if let Ok(mut skip) = self.shared.skip.lock() {
            skip.extend(episodes);
        }
    }

    /// One line per failed stream, as printed.
    pub fn failures(&self) -> Vec<String> {
        self.shared.failures.lock().map(|f| f.clone()).unwrap_or_default()
    }

    /// Starts accepting: sender k (in connection order) is lane k, fed to worker k mod `peers`.
    fn start(&self, peers: usize) -> Vec<Mutex<Option<Receiver<SourceItem>>>> {
        let (senders, receivers): (Vec<Sender<SourceItem>>, Vec<Receiver<SourceItem>>) = (0..peers).map(|_| crossbeam_channel::bounded(QUEUE)).unzip();
        let listener = self.listener.lock().ok().and_then(|mut l| l.take());
        let (schema, shared, count) = (self.schema.clone(), self.shared.clone(), self.senders);
        std::thread::spawn(move || {
            let Some(listener) = listener else { return };
            if listener.set_nonblocking(true).is_err() {
                return;
            }
            let mut lane = 0;
            while lane < count {
                if shared.stopping() {
                    for l in lane..count {
                        let _ = senders[l % peers].send(SourceItem::Lane(l, LaneItem::Close));
                    }
                    return;
                }
                match listener.accept() {
                    Ok((socket, from)) => {
                        let (tx, schema, shared) = (senders[lane % peers].clone(), schema.clone(), shared.clone());
                        std::thread::spawn(move || read_stream(lane, socket, from, &schema, &tx, &shared));
                        lane += 1;
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(5)),
                    Err(e) => {
                        shared.fail(format!("stream source: accepting a sender: {e}"));
                        std::thread::sleep(Duration::from_millis(50));
                    }
                }
            }
        });
        receivers.into_iter().map(|r| Mutex::new(Some(r))).collect()
    }
}

impl FrameSource for StreamSource {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn lanes(&self) -> usize {
        self.senders
    }
    fn abandoned(&self, episode: i64) -> bool {
        self.shared.abandoned.lock().map(|a| a.contains(&episode)).unwrap_or(true)
    }
    fn cancel(&self) {
        self.shared.cancelled.store(true, Ordering::SeqCst);
    }
    fn items(&self, worker: usize, peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let receivers = self.receivers.get_or_init(|| self.start(peers.max(1)));
        if receivers.len() != peers.max(1) {
            return Err(Error::Internal(format!("stream source started for {} workers, asked by {peers}", receivers.len())));
        }
        let receiver = receivers[worker].lock().map_err(|_| Error::Internal("stream source poisoned".into()))?.take();
        let Some(receiver) = receiver else { return Err(Error::Internal(format!("worker {worker} read the stream source twice"))) };
        // The lanes of other workers are closed here at once.
        let others: Vec<Result<SourceItem>> =
            (0..self.senders).filter(|l| l % peers.max(1) != worker).map(|l| Ok(SourceItem::Lane(l, LaneItem::Close))).collect();
        Ok(Box::new(others.into_iter().chain(std::iter::from_fn(move || match receiver.recv_timeout(Duration::from_millis(1)) {
            Ok(item) => Some(Ok(item)),
            Err(RecvTimeoutError::Timeout) => Some(Ok(SourceItem::Idle)),
            Err(RecvTimeoutError::Disconnected) => None,
        }))))
    }
}

/// A socket read that gives up once the source is stopping, even while bytes keep coming.
struct Stoppable<'a>(TcpStream, &'a Shared);

impl Read for Stoppable<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            if self.1.stopping() {
                return Err(std::io::Error::other("the run was stopped"));
            }
            match self.0.read(buf) {
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                other => return other,
            }
        }
    }
}

/// Reads sender `lane`'s stream into `tx`; see the module docs for what fails.
fn read_stream(lane: usize, socket: TcpStream, from: SocketAddr, schema: &SchemaRef, tx: &Sender<SourceItem>, shared: &Shared) {
    let sender = format!("sender {from}");
    // The episode in progress, and whether it goes to the dataflow (not one a resumed run has).
    let mut current: Option<(i64, bool)> = None;
    // A full queue waits, unless the source is stopping.
    let send = |item: LaneItem| {
        let mut item = SourceItem::Lane(lane, item);
        loop {
            match tx.send_timeout(item, Duration::from_millis(100)) {
                Ok(()) => return true,
                Err(crossbeam_channel::SendTimeoutError::Timeout(back)) if !shared.stopping() => item = back,
                Err(_) => return false,
            }
        }
    };
    shared.move_lane(lane, Some(shared.start_position()));
    let result = (|| -> std::result::Result<(), String> {
        socket.set_nonblocking(false).map_err(|e| e.to_string())?;
        socket.set_read_timeout(Some(Duration::from_millis(100))).map_err(|e| e.to_string())?;
        let mut socket = Stoppable(socket, shared);
        let mut decoder = StreamDecoder::new();
        let mut conform: Option<Conform> = None;
        let mut chunk = vec![0u8; 1 << 16];
        loop {
            let n = socket.read(&mut chunk).map_err(|e| format!("the stream broke off ({e})"))?;
            if n == 0 {
                // `finish` refuses a stream cut inside a message and accepts one at its
                // end-of-stream marker or between messages; bytes after the marker are refused
                // ("Unexpected EOS"), so a probe byte then tells the last two apart.
                let cut = decoder.finish().is_err() || decoder.decode(&mut Buffer::from(vec![0xFFu8])).is_ok();
                if cut {
                    return Err("the stream broke off (closed without the end-of-stream marker)".into());
                }
                break;
            }
            let mut buffer = Buffer::from(chunk[..n].to_vec());
            while !buffer.is_empty() {
                let decoded = decoder.decode(&mut buffer).map_err(|e| format!("the stream does not decode as Arrow IPC ({e})"))?;
                if conform.is_none()
                    && let Some(sent) = decoder.schema()
                {
                    conform = Some(Conform::new(&sent, schema)?);
                }
                let (Some(batch), Some(conform)) = (decoded, &conform) else { continue };
                for (episode, frames) in batch::split_by_episode(&conform.apply(&batch)?).map_err(|e| e.to_string())? {
                    if episode < 0 {
                        return Err(format!("episode_index {episode} is negative"));
                    }
                    if current.map(|(c, _)| c) != Some(episode) {
                        if let Some((previous, sent)) = current {
                            if episode < previous {
                                return Err(format!("episode {episode} came after episode {previous}; a sender's episodes must increase"));
                            }
                            if sent && !send(LaneItem::EndEpisode(previous)) {
                                return Ok(());
                            }
                            current = None;
                        }
                        let sent = {
                            let skip = shared.skip.lock().map_err(|_| "poisoned".to_string())?;
                            // A resumed output cannot take an episode before its last one.
                            let last = skip.last().copied();
                            if !skip.contains(&episode) && last.is_some_and(|last| episode < last) {
                                shared.fail(format!(
                                    "{sender}, episode {episode}: the resumed output already holds episodes up to {}; the episode is dropped",
                                    last.unwrap_or_default()
                                ));
                            }
                            !skip.contains(&episode) && last.is_none_or(|last| episode > last)
                        };
                        let mut claimed = shared.claimed.lock().map_err(|_| "poisoned".to_string())?;
                        if let Some(other) = claimed.get(&episode) {
                            return Err(format!("episode {episode} already came from {other}"));
                        }
                        claimed.insert(episode, sender.clone());
                        drop(claimed);
                        current = Some((episode, sent));
                        shared.move_lane(lane, Some(episode));
                        // An episode only dropped costs no memory: it moves the lane, unheld.
                        if sent && !shared.wait_for_window(lane, episode) {
                            return Ok(());
                        }
                    }
                    if current.is_some_and(|(_, sent)| sent) && !send(LaneItem::Frames(frames)) {
                        return Ok(());
                    }
                }
            }
        }
        if let Some((last, true)) = current.take() {
            send(LaneItem::EndEpisode(last));
        }
        Ok(())
    })();
    if let Err(why) = result {
        match current {
            Some((episode, true)) => {
                if let Ok(mut a) = shared.abandoned.lock() {
                    a.insert(episode);
                }
                shared.fail(format!("{sender}, episode {episode}: {why}; the episode is dropped"));
            }
            _ => shared.fail(format!("{sender}: {why}")),
        }
    }
    // Abandoned above before its lane closes, so the sink knows it by the time the episode ends.
    shared.move_lane(lane, None);
    send(LaneItem::Close);
}

/// How a sender's columns become the frame schema's: by name, each as it is or from its
/// stored form.
struct Conform {
    schema: SchemaRef,
    /// For each frame column, the sender's column and whether it is in the stored form.
    columns: Vec<(usize, bool)>,
}

impl Conform {
    fn new(sent: &SchemaRef, schema: &SchemaRef) -> std::result::Result<Self, String> {
        let columns = schema
            .fields()
            .iter()
            .map(|f| {
                let (i, got) = sent.column_with_name(f.name()).ok_or_else(|| format!("its schema has no column {} (expected {})", f.name(), names(schema)))?;
                if got.data_type().equals_datatype(f.data_type()) {
                    Ok((i, false))
                } else if stored::is_stored_form(f.data_type(), got.data_type()) {
                    Ok((i, true))
                } else {
                    Err(format!("its column {} is {}, expected {}", f.name(), got.data_type(), f.data_type()))
                }
            })
            .collect::<std::result::Result<Vec<_>, String>>()?;
        if let Some(extra) = sent.fields().iter().find(|f| schema.column_with_name(f.name()).is_none()) {
            return Err(format!("its schema has a column {} that the frames do not (expected {})", extra.name(), names(schema)));
        }
        Ok(Self { schema: schema.clone(), columns })
    }

    fn apply(&self, batch: &RecordBatch) -> std::result::Result<RecordBatch, String> {
        let columns =
            self.schema
                .fields()
                .iter()
                .zip(&self.columns)
                .map(|(f, &(i, is_stored))| {
                    if is_stored { stored::to_memory(batch.column(i), f.data_type(), f.name()).map_err(|e| e.to_string()) } else { Ok(batch.column(i).clone()) }
                })
                .collect::<std::result::Result<Vec<_>, String>>()?;
        RecordBatch::try_new(self.schema.clone(), columns).map_err(|e| e.to_string())
    }
}

fn names(schema: &SchemaRef) -> String {
    schema.fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>().join(", ")
}

/// Streams `episodes` (one batch each, in increasing episode order) of `schema` to the stream
/// source at `address` as one Arrow IPC stream, ending it cleanly; returns the episodes sent.
pub fn send_episodes(address: &str, schema: &SchemaRef, episodes: impl IntoIterator<Item = Result<RecordBatch>>) -> Result<usize> {
    // The run may still be starting: a refused connection is tried again for a while.
    let deadline = std::time::Instant::now() + CONNECT_PATIENCE;
    let socket = loop {
        match TcpStream::connect(address) {
            Ok(socket) => break socket,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused && std::time::Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(50))
            }
            Err(e) => return Err(Error::Config(format!("--stream-to {address}: cannot connect: {e}"))),
        }
    };
    let io = |e: std::io::Error| Error::Dataflow(format!("streaming to {address}: {e}"));
    let mut writer = StreamWriter::try_new(std::io::BufWriter::new(socket), schema)?;
    let mut sent = 0;
    for frames in episodes {
        writer.write(&frames?)?;
        writer.flush()?;
        sent += 1;
    }
    writer.finish()?;
    writer.into_inner()?.flush().map_err(io)?;
    Ok(sent)
}
