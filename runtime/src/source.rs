//! Where views come from: one trait for every camera, so enroll, recognize and eval share a path.
//!
//! A source is written as text on the command line:
//! - `grid:DIR`: a captured view grid, one image per pose named `e<E>_a<A>.<ext>` with `E` the
//!   elevation index (0 = lowest) and `A` the azimuth index (0 = azimuth 0 degrees), `ext` one of
//!   png, jpg, jpeg, ppm, pgm, pnm. The walk starts at the `start` pose.
//! - `dataset:FILE#OBJECT`: an object (name or index) of a view-grid dataset, from `start`.
//! - `rig:COMMAND`: a camera rig driver, started with `sh -c COMMAND`, speaking the rig protocol
//!   (see [`RigSource`]).
//! - `-`: a camera feed on stdin, a stream of encoded frames (PNG, JPEG or PNM back to back, as
//!   `ffmpeg -f image2pipe` writes them); the first frame is taken at `start`, and before each
//!   next frame the move to make is printed on stderr for the operator or robot.
//! - `raw:WxH`: a camera feed on stdin of raw 8-bit gray frames, `W * H` bytes each, back to
//!   back with no header (`ffmpeg -f rawvideo -pix_fmt gray`); moves are printed as for `-`.
//!
//! Sources deliver [`Frame`]s as they come (encoded bytes, raw pixels); the recognizer converts
//! them to views ([`crate::view::frame_to_view`]).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::Duration;

use crate::limits::{
    read_limited, MAX_ENCODED_FRAME_BYTES, MAX_RIG_FRAME_BYTES, MAX_RIG_LINE_BYTES, MAX_STREAM_FRAME_BYTES,
};
use crate::view::{check_dimensions, Frame};

use crate::data::dataset::ViewGridDataset;
use metaview_core::geometry::{GridSpec, Move, Pose};

/// A source that cannot deliver a view.
#[derive(Debug, thiserror::Error)]
#[error("{source_name}: {message}")]
pub struct SourceError {
    pub source_name: String,
    pub message: String,
}

/// A camera that can be moved over the view grid.
pub trait ViewSource {
    /// A name for messages.
    fn name(&self) -> String;
    /// The first frame and the pose it was taken at.
    fn start(&mut self) -> Result<(Pose, Frame), SourceError>;
    /// Moves by `mv` (azimuth wraps, elevation clamps), then the frame and the new pose.
    fn step(&mut self, mv: Move) -> Result<(Pose, Frame), SourceError>;
    /// What to call the frame delivered last, in messages about it (a file, a frame number).
    fn frame_name(&self) -> String;
}

/// Opens the source written as `spec` (see the module documentation).
pub fn open_source(
    spec: &str,
    grid: GridSpec,
    start: Pose,
    rig_timeout: Duration,
) -> Result<Box<dyn ViewSource>, SourceError> {
    let bad = |message: String| SourceError { source_name: spec.to_string(), message };
    if spec == "-" {
        return Ok(Box::new(FrameStreamSource::new("stdin", Box::new(std::io::stdin().lock()), grid, start)));
    }
    if let Some(size) = spec.strip_prefix("raw:") {
        let (w, h) = size
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
            .ok_or_else(|| bad("expected raw:WxH, e.g. raw:640x480".into()))?;
        check_dimensions(w, h).map_err(|e| bad(e.to_string()))?;
        return Ok(Box::new(FrameStreamSource::raw("stdin", Box::new(std::io::stdin().lock()), grid, start, w, h)));
    }
    if let Some(dir) = spec.strip_prefix("grid:") {
        let dir = PathBuf::from(dir);
        if !dir.is_dir() {
            return Err(bad("not a folder".into()));
        }
        return Ok(Box::new(GridFolderSource { dir, grid, pose: start }));
    }
    if let Some(rest) = spec.strip_prefix("dataset:") {
        let (file, object) = rest.rsplit_once('#').ok_or_else(|| bad("expected dataset:FILE#OBJECT".into()))?;
        let dataset = ViewGridDataset::open(Path::new(file)).map_err(|e| bad(e.to_string()))?;
        if *dataset.grid() != grid {
            return Err(bad(format!("the dataset's grid {} is not the model's grid {grid}", dataset.grid())));
        }
        let index = dataset
            .find_object(object)
            .or_else(|| object.parse::<usize>().ok().filter(|&i| i < dataset.len()))
            .ok_or_else(|| bad(format!("no object `{object}` (by name or index below {})", dataset.len())))?;
        return Ok(Box::new(DatasetSource::new(Arc::new(dataset), index, start)));
    }
    if let Some(command) = spec.strip_prefix("rig:") {
        return Ok(Box::new(RigSource::spawn(command, grid, rig_timeout)?));
    }
    Err(bad("unknown source: expected grid:DIR, dataset:FILE#OBJECT, rig:COMMAND, raw:WxH or -".into()))
}

/// An object of a view-grid dataset.
pub struct DatasetSource {
    dataset: Arc<ViewGridDataset>,
    object: usize,
    pose: Pose,
}

impl DatasetSource {
    pub fn new(dataset: Arc<ViewGridDataset>, object: usize, start: Pose) -> DatasetSource {
        DatasetSource { dataset, object, pose: start }
    }

    fn frame(&self) -> Frame {
        let s = self.dataset.image_size() as u32;
        Frame::Gray { width: s, height: s, pixels: self.dataset.view(self.object, self.pose).to_vec() }
    }
}

impl ViewSource for DatasetSource {
    fn name(&self) -> String {
        format!("{}#{}", self.dataset.path().display(), self.dataset.objects()[self.object].name)
    }

    fn frame_name(&self) -> String {
        format!("{} view ({}, {})", self.name(), self.pose.elevation, self.pose.azimuth)
    }

    fn start(&mut self) -> Result<(Pose, Frame), SourceError> {
        Ok((self.pose, self.frame()))
    }

    fn step(&mut self, mv: Move) -> Result<(Pose, Frame), SourceError> {
        self.pose = self.dataset.grid().apply(self.pose, mv);
        Ok((self.pose, self.frame()))
    }
}

/// A folder of captured views, `e<E>_a<A>.<ext>`.
pub struct GridFolderSource {
    dir: PathBuf,
    grid: GridSpec,
    pose: Pose,
}

/// File name stem of a pose's image in a grid folder.
pub fn grid_file_stem(pose: Pose) -> String {
    format!("e{}_a{}", pose.elevation, pose.azimuth)
}

impl GridFolderSource {
    fn frame(&self) -> Result<(Pose, Frame), SourceError> {
        let stem = grid_file_stem(self.pose);
        for ext in ["png", "jpg", "jpeg", "ppm", "pgm", "pnm"] {
            let path = self.dir.join(format!("{stem}.{ext}"));
            if path.exists() {
                let bytes = read_limited(&path, MAX_ENCODED_FRAME_BYTES)
                    .map_err(|e| SourceError { source_name: path.display().to_string(), message: e.to_string() })?;
                return Ok((self.pose, Frame::Encoded(bytes)));
            }
        }
        Err(SourceError { source_name: self.name(), message: format!("no image {stem}.png (or .jpg, .ppm, .pgm)") })
    }
}

impl ViewSource for GridFolderSource {
    fn name(&self) -> String {
        self.dir.display().to_string()
    }

    fn frame_name(&self) -> String {
        let stem = grid_file_stem(self.pose);
        ["png", "jpg", "jpeg", "ppm", "pgm", "pnm"]
            .iter()
            .map(|ext| self.dir.join(format!("{stem}.{ext}")))
            .find(|p| p.exists())
            .unwrap_or_else(|| self.dir.join(stem))
            .display()
            .to_string()
    }

    fn start(&mut self) -> Result<(Pose, Frame), SourceError> {
        self.frame()
    }

    fn step(&mut self, mv: Move) -> Result<(Pose, Frame), SourceError> {
        self.pose = self.grid.apply(self.pose, mv);
        self.frame()
    }
}

/// Reads one encoded frame (PNG, JPEG or binary PNM/PAM) from a stream of frames written back
/// to back. `Ok(None)` at a clean end of stream. A frame may take at most
/// [`MAX_STREAM_FRAME_BYTES`]: sizes claimed by headers and chunks are checked, with checked
/// arithmetic, before they are read, and bytes are stored as they arrive, never reserved ahead
/// for a claim.
pub fn read_encoded_frame(reader: &mut dyn BufRead) -> std::io::Result<Option<Vec<u8>>> {
    let invalid = |m: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, m.to_string());
    loop {
        match reader.fill_buf() {
            Ok([]) => return Ok(None),
            Ok(_) => break,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        }
    }
    let mut frame = Vec::new();
    let mut byte = [0u8; 1];
    let take = |reader: &mut dyn BufRead, frame: &mut Vec<u8>, n: usize| -> std::io::Result<()> {
        if frame.len().checked_add(n).is_none_or(|end| end as u64 > MAX_STREAM_FRAME_BYTES) {
            return Err(invalid(&format!("a frame of more than {MAX_STREAM_FRAME_BYTES} bytes")));
        }
        let got = std::io::Read::take(&mut *reader, n as u64).read_to_end(frame)?;
        if got < n {
            return Err(invalid("the stream ends inside a frame"));
        }
        Ok(())
    };
    take(reader, &mut frame, 2)?;
    match [frame[0], frame[1]] {
        [0x89, b'P'] => {
            take(reader, &mut frame, 6)?;
            loop {
                let at = frame.len();
                take(reader, &mut frame, 8)?;
                let length = u32::from_be_bytes([frame[at], frame[at + 1], frame[at + 2], frame[at + 3]]) as usize;
                let kind = [frame[at + 4], frame[at + 5], frame[at + 6], frame[at + 7]];
                // The chunk's data and its CRC.
                take(reader, &mut frame, length.saturating_add(4))?;
                if &kind == b"IEND" {
                    return Ok(Some(frame));
                }
            }
        }
        [0xFF, 0xD8] => {
            // Marker segments carry their length; entropy-coded scan data escapes 0xFF as 0xFF 0x00
            // (and restart markers), so the marker after a scan is found by scanning.
            let mut pending: Option<u8> = None;
            loop {
                let marker = match pending.take() {
                    Some(m) => m,
                    None => {
                        if read_byte(reader, &mut frame)? != 0xFF {
                            return Err(invalid("corrupt JPEG: expected a marker"));
                        }
                        next_marker(reader, &mut frame)?
                    }
                };
                match marker {
                    0xD9 => return Ok(Some(frame)),
                    0x01 | 0xD0..=0xD7 => continue,
                    // A frame cut short and the next one's start: its length would swallow the
                    // next frame.
                    0xD8 => return Err(invalid("corrupt JPEG: a new frame (SOI) starts inside this one")),
                    _ => {}
                }
                let length = u16::from_be_bytes([read_byte(reader, &mut frame)?, read_byte(reader, &mut frame)?]);
                take(reader, &mut frame, (length as usize).saturating_sub(2))?;
                if marker == 0xDA {
                    loop {
                        if read_byte(reader, &mut frame)? != 0xFF {
                            continue;
                        }
                        match next_marker(reader, &mut frame)? {
                            0x00 | 0xD0..=0xD7 => continue,
                            m => {
                                pending = Some(m);
                                break;
                            }
                        }
                    }
                }
            }
        }
        [b'P', kind @ b'1'..=b'6'] => {
            // Header: magic, width, height, (maxval), each separated by whitespace or comments.
            let fields = if matches!(kind, b'1' | b'4') { 2 } else { 3 };
            let mut values = Vec::new();
            let mut current = String::new();
            // Comments may be long, but a header is bounded too.
            let mut next = |reader: &mut dyn BufRead, frame: &mut Vec<u8>| -> std::io::Result<u8> {
                if frame.len() >= MAX_PNM_HEADER_BYTES {
                    return Err(invalid(&format!("corrupt PNM header: longer than {MAX_PNM_HEADER_BYTES} bytes")));
                }
                reader.read_exact(&mut byte).map_err(|_| invalid("the stream ends inside a PNM header"))?;
                frame.push(byte[0]);
                Ok(byte[0])
            };
            while values.len() < fields {
                match next(reader, &mut frame)? {
                    b'#' => while next(reader, &mut frame)? != b'\n' {},
                    c if c.is_ascii_whitespace() => {
                        if !current.is_empty() {
                            values.push(current.parse::<usize>().map_err(|_| invalid("corrupt PNM header"))?);
                            current.clear();
                        }
                    }
                    c if c.is_ascii_digit() => current.push(c as char),
                    _ => return Err(invalid("corrupt PNM header")),
                }
            }
            if !current.is_empty() {
                return Err(invalid("corrupt PNM header"));
            }
            let (w, h) = (values[0], values[1]);
            let depth = if fields == 3 && values[2] > 255 { 2 } else { 1 };
            let body = match kind {
                b'4' => product(&[w.div_ceil(8), h]),
                b'5' => product(&[w, h, depth]),
                b'6' => product(&[3, w, h, depth]),
                _ => return Err(invalid("ASCII PNM frames cannot be delimited in a stream; use P5 or P6")),
            };
            let body = body.ok_or_else(|| invalid(&format!("a {w}x{h} PNM frame is too large")))?;
            take(reader, &mut frame, body)?;
            Ok(Some(frame))
        }
        [b'P', b'7'] => {
            // PAM: `KEY value` header lines up to ENDHDR.
            let (mut width, mut height, mut depth, mut maxval) = (0usize, 0usize, 0usize, 0usize);
            loop {
                let mut line = Vec::new();
                while line.last() != Some(&b'\n') {
                    line.push(read_byte(reader, &mut frame)?);
                    if line.len() > 256 {
                        return Err(invalid("corrupt PAM header"));
                    }
                }
                let text = String::from_utf8_lossy(&line);
                let mut words = text.split_whitespace();
                let (key, value) = (words.next().unwrap_or(""), words.next().and_then(|v| v.parse::<usize>().ok()));
                match (key, value) {
                    ("ENDHDR", _) => break,
                    ("WIDTH", Some(v)) => width = v,
                    ("HEIGHT", Some(v)) => height = v,
                    ("DEPTH", Some(v)) => depth = v,
                    ("MAXVAL", Some(v)) => maxval = v,
                    _ => {}
                }
            }
            let body = product(&[width, height, depth, if maxval > 255 { 2 } else { 1 }])
                .ok_or_else(|| invalid(&format!("a {width}x{height}x{depth} PAM frame is too large")))?;
            if body == 0 {
                return Err(invalid("corrupt PAM header"));
            }
            take(reader, &mut frame, body)?;
            Ok(Some(frame))
        }
        _ => Err(invalid("not a PNG, JPEG or PNM frame")),
    }
}

/// Longest PNM header (magic, sizes, comments) of a stream frame, in bytes.
const MAX_PNM_HEADER_BYTES: usize = 4096;

/// The product of a header's sizes, or `None` when it overflows.
fn product(factors: &[usize]) -> Option<usize> {
    factors.iter().try_fold(1usize, |p, &f| p.checked_mul(f))
}

fn read_byte(reader: &mut dyn BufRead, frame: &mut Vec<u8>) -> std::io::Result<u8> {
    if frame.len() as u64 >= MAX_STREAM_FRAME_BYTES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("a frame of more than {MAX_STREAM_FRAME_BYTES} bytes"),
        ));
    }
    let mut byte = [0u8; 1];
    reader
        .read_exact(&mut byte)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "the stream ends inside a frame"))?;
    frame.push(byte[0]);
    Ok(byte[0])
}

/// The marker code after a 0xFF, skipping fill bytes.
fn next_marker(reader: &mut dyn BufRead, frame: &mut Vec<u8>) -> std::io::Result<u8> {
    loop {
        let m = read_byte(reader, frame)?;
        if m != 0xFF {
            return Ok(m);
        }
    }
}

/// A stream of frames (stdin), encoded (`-`) or raw gray of a fixed size (`raw:WxH`); poses are
/// tracked from the start pose.
pub struct FrameStreamSource {
    name: String,
    reader: Box<dyn BufRead>,
    grid: GridSpec,
    pose: Pose,
    frames: usize,
    /// `Some((width, height))` for raw gray frames.
    raw: Option<(u32, u32)>,
}

impl FrameStreamSource {
    /// Encoded frames (PNG, JPEG, PNM) back to back.
    pub fn new(name: &str, reader: Box<dyn BufRead>, grid: GridSpec, start: Pose) -> FrameStreamSource {
        FrameStreamSource { name: name.to_string(), reader, grid, pose: start, frames: 0, raw: None }
    }

    /// Raw 8-bit gray frames of `width x height` (which must have passed [`check_dimensions`]).
    pub fn raw(name: &str, reader: Box<dyn BufRead>, grid: GridSpec, start: Pose, width: u32, height: u32) -> Self {
        FrameStreamSource { raw: Some((width, height)), ..FrameStreamSource::new(name, reader, grid, start) }
    }

    fn next_frame(&mut self) -> Result<(Pose, Frame), SourceError> {
        let number = self.frames;
        let fail = |message: String| SourceError { source_name: format!("{} frame {number}", self.name), message };
        let frame = match self.raw {
            None => Frame::Encoded(
                read_encoded_frame(&mut self.reader)
                    .map_err(|e| fail(e.to_string()))?
                    .ok_or_else(|| fail("the stream ended before this frame".into()))?,
            ),
            Some((width, height)) => {
                let mut pixels = vec![0u8; width as usize * height as usize];
                let mut filled = 0;
                while filled < pixels.len() {
                    match self.reader.read(&mut pixels[filled..]) {
                        Ok(0) if filled == 0 => return Err(fail("the stream ended before this frame".into())),
                        Ok(0) => {
                            return Err(fail(format!("the stream ended after {filled} of {} bytes", pixels.len())))
                        }
                        Ok(n) => filled += n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(fail(format!("cannot read: {e}"))),
                    }
                }
                Frame::Gray { width, height, pixels }
            }
        };
        self.frames += 1;
        Ok((self.pose, frame))
    }
}

impl ViewSource for FrameStreamSource {
    fn name(&self) -> String {
        match self.raw {
            None => self.name.clone(),
            Some((w, h)) => format!("{} (raw {w}x{h})", self.name),
        }
    }

    fn frame_name(&self) -> String {
        format!("{} frame {}", self.name, self.frames.saturating_sub(1))
    }

    fn start(&mut self) -> Result<(Pose, Frame), SourceError> {
        self.next_frame()
    }

    fn step(&mut self, mv: Move) -> Result<(Pose, Frame), SourceError> {
        self.pose = self.grid.apply(self.pose, mv);
        announce_move(&self.grid, self.pose, mv, self.frames);
        self.next_frame()
    }
}

/// Tells the operator (stderr) where to move the camera before frame `next`.
fn announce_move(grid: &GridSpec, pose: Pose, mv: Move, next: usize) {
    let (e, a) = grid.angles_deg(pose);
    eprintln!(
        "move the camera by ({:+}, {:+}) grid steps to elevation {e} deg, azimuth {a} deg, then send frame {next}",
        mv.d_elevation, mv.d_azimuth
    );
}

/// A camera rig driver as a child process, speaking the rig protocol (version 1) on its stdin
/// and stdout, one request and one answer at a time:
///
/// - on start the driver prints `METAVIEW-RIG 1 <grid>` (e.g. `METAVIEW-RIG 1 5x6`, the grid as
///   `elevations x azimuths`);
/// - `CAPTURE` asks for a frame at the current pose; `MOVE <d_elevation> <d_azimuth>` moves (the
///   driver wraps the azimuth and clamps the elevation) and asks for a frame;
/// - the driver answers `FRAME <elevation index> <azimuth index> <byte count>`, a newline, then
///   that many bytes of an encoded image (PNG, JPEG or PNM); or `ERROR <message>`;
/// - `QUIT` ends the session; the driver exits.
///
/// A driver that dies, sends anything else, or takes longer than the timeout is an error.
pub struct RigSource {
    command: String,
    child: Child,
    stdin: Option<ChildStdin>,
    answers: Receiver<Result<RigFrame, RigProtocolError>>,
    grid: GridSpec,
    timeout: Duration,
    frames: usize,
    /// The pose the driver reported last.
    pose: Option<Pose>,
    /// Registers the driver's process group with the signal thread while the session lasts
    /// (dropped after [`Drop::drop`] has ended the group).
    _group: Option<crate::process::GroupGuard>,
}

impl RigSource {
    /// Starts `command` with `sh -c` (the `rig:COMMAND` source: a shell command by design) and
    /// checks its greeting.
    pub fn spawn(command: &str, grid: GridSpec, timeout: Duration) -> Result<RigSource, SourceError> {
        let mut driver = Command::new("sh");
        driver.arg("-c").arg(command);
        Self::start(driver, command.to_string(), grid, timeout)
    }

    /// Starts the driver `program` with the arguments `args`, with no shell between (so any
    /// bytes in them are passed as they are), and checks its greeting.
    pub fn spawn_program(
        program: &std::path::Path,
        args: &[std::ffi::OsString],
        grid: GridSpec,
        timeout: Duration,
    ) -> Result<RigSource, SourceError> {
        let mut driver = Command::new(program);
        driver.args(args);
        let name = std::iter::once(program.as_os_str())
            .chain(args.iter().map(|a| a.as_os_str()))
            .map(|a| a.to_string_lossy())
            .collect::<Vec<_>>()
            .join(" ");
        Self::start(driver, name, grid, timeout)
    }

    fn start(
        mut driver: Command,
        command: String,
        grid: GridSpec,
        timeout: Duration,
    ) -> Result<RigSource, SourceError> {
        let fail = |message: String| SourceError { source_name: format!("rig `{command}`"), message };
        driver.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        // The driver and everything it starts get a process group of their own, ended as one.
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut driver, 0);
        let mut child = driver.spawn().map_err(|e| fail(format!("cannot start: {e}")))?;
        let group = i32::try_from(child.id()).ok().map(crate::process::guard_process_group);
        let stdout = child.stdout.take().expect("piped");
        let stdin = child.stdin.take();
        let (greeting_tx, greeting_rx) = std::sync::mpsc::channel();
        let (tx, answers) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stdout);
            let greeting = read_rig_line(&mut reader);
            if greeting_tx.send(greeting).is_err() {
                return;
            }
            loop {
                let answer = read_rig_answer(&mut reader);
                let end = answer.is_err();
                if tx.send(answer).is_err() || end {
                    return;
                }
            }
        });
        let rig = RigSource {
            command: command.clone(),
            child,
            stdin,
            answers,
            grid,
            timeout,
            frames: 0,
            pose: None,
            _group: group,
        };
        let greeting = match greeting_rx.recv_timeout(timeout) {
            Ok(Ok(Some(line))) => line,
            Ok(Ok(None)) | Err(RecvTimeoutError::Disconnected) => {
                return Err(fail("exited before its greeting".into()))
            }
            Ok(Err(message)) => return Err(fail(format!("bad greeting: {message}"))),
            Err(RecvTimeoutError::Timeout) => return Err(fail(format!("no greeting within {timeout:?}"))),
        };
        let expected = format!("METAVIEW-RIG 1 {}x{}", grid.elevation_count(), grid.azimuth_count());
        if greeting != expected {
            return Err(fail(format!("greeted `{}`, expected `{expected}`", printable(&greeting))));
        }
        Ok(rig)
    }

    /// Sends one request and waits for its frame. After a `MOVE` the driver must report the pose
    /// the move leads to from the last one it reported (azimuth wrapped, elevation clamped): a
    /// rig that did not move is an error, not a second look at the same view.
    fn request(&mut self, line: &str, mv: Option<Move>) -> Result<(Pose, Frame), SourceError> {
        let number = self.frames;
        let command = self.command.clone();
        let fail = |message: String| SourceError { source_name: format!("rig `{command}` frame {number}"), message };
        let stdin = self.stdin.as_mut().ok_or_else(|| fail("closed".into()))?;
        stdin.write_all(line.as_bytes()).and_then(|_| stdin.flush()).map_err(|e| match e.kind() {
            std::io::ErrorKind::BrokenPipe => fail(CLOSED_INPUT.into()),
            _ => fail(format!("cannot send: {e}")),
        })?;
        let (e, a, bytes) = match self.answer() {
            Ok(Ok(frame)) => frame,
            Ok(Err(e)) => return Err(fail(e.to_string())),
            Err(Waited::Timeout) => return Err(fail(format!("no answer within {:?}", self.timeout))),
            Err(Waited::InputClosed) => return Err(fail(CLOSED_INPUT.into())),
            Err(Waited::Exited) => return Err(fail("the driver exited".into())),
        };
        let pose = self.grid.pose(e, a).map_err(|err| fail(format!("reported pose ({e}, {a}): {err}")))?;
        if let (Some(mv), Some(from)) = (mv, self.pose) {
            let expected = self.grid.apply(from, mv);
            if pose != expected {
                return Err(fail(format!(
                    "reported pose ({e}, {a}) after MOVE {} {} from ({}, {}); the move leads to ({}, {})",
                    mv.d_elevation, mv.d_azimuth, from.elevation, from.azimuth, expected.elevation, expected.azimuth
                )));
            }
        }
        self.pose = Some(pose);
        self.frames += 1;
        Ok((pose, Frame::Encoded(bytes)))
    }

    /// The driver's next answer, waited for at most the timeout. The wait is cut into slices;
    /// between them the request pipe is polled, so a driver that closed its input (and so will
    /// never read the request) is told apart from a slow one at once, not after the timeout.
    fn answer(&self) -> Result<Result<RigFrame, RigProtocolError>, Waited> {
        let deadline = std::time::Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match self.answers.recv_timeout(left.min(Duration::from_millis(20))) {
                Ok(answer) => return Ok(answer),
                Err(RecvTimeoutError::Disconnected) => return Err(Waited::Exited),
                Err(RecvTimeoutError::Timeout) if left.is_zero() => return Err(Waited::Timeout),
                Err(RecvTimeoutError::Timeout) => {}
            }
            if self.stdin.as_ref().is_some_and(input_closed) {
                // An answer may have been written just before the driver closed its input.
                return self.answers.try_recv().map_err(|_| Waited::InputClosed);
            }
        }
    }
}

/// What [`RigSource::answer`] waited for in vain.
enum Waited {
    Timeout,
    InputClosed,
    Exited,
}

const CLOSED_INPUT: &str = "the driver closed its input (stdin) without answering";

/// Whether the reading end of the driver's input pipe is closed: `poll` reports `POLLERR` on a
/// pipe's writing end once no process holds the reading end.
#[cfg(unix)]
fn input_closed(stdin: &ChildStdin) -> bool {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd { fd: stdin.as_raw_fd(), events: libc::POLLOUT, revents: 0 };
    // SAFETY: poll(2) on one valid pollfd that lives across the call, with a zero timeout.
    let n = unsafe { libc::poll(&mut fd, 1, 0) };
    n == 1 && fd.revents & libc::POLLERR != 0
}

#[cfg(not(unix))]
fn input_closed(_stdin: &ChildStdin) -> bool {
    false
}

/// A rig driver's frame: elevation index, azimuth index, encoded image bytes.
pub type RigFrame = (usize, usize, Vec<u8>);

/// Why a rig driver's output is not a protocol line or answer. Driver text in a message is cut
/// to 80 characters with control characters escaped.
#[derive(Debug, thiserror::Error)]
pub enum RigProtocolError {
    /// The I/O error is kept whole, not chained (the message already holds it).
    #[error("unreadable answer: {0}")]
    Unreadable(std::io::Error),
    #[error("the driver's output ends inside a line")]
    EndsInsideLine,
    #[error("a line longer than {MAX_RIG_LINE_BYTES} bytes")]
    LongLine,
    #[error("a line that is not UTF-8")]
    NotUtf8,
    #[error("the driver closed its output")]
    Closed,
    #[error("the driver reports: {0}")]
    Reports(String),
    #[error("garbage from the driver: `{0}`")]
    Garbage(String),
    #[error("a frame of {0} bytes (the limit is 1 to {MAX_RIG_FRAME_BYTES})")]
    FrameSize(u64),
    #[error("the driver stopped inside a frame")]
    StoppedInFrame,
}

/// One protocol line of a rig driver without its `\n` (and a `\r` before it), read at most
/// [`MAX_RIG_LINE_BYTES`] bytes at a time: `Ok(None)` at the end of the driver's output, an
/// error for a longer line, one that is not UTF-8, or a failed read. A driver that writes bytes
/// and never a newline costs this bound, not memory without end.
pub fn read_rig_line(reader: &mut impl BufRead) -> Result<Option<String>, RigProtocolError> {
    let mut line = Vec::new();
    loop {
        let buffer = match reader.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(RigProtocolError::Unreadable(e)),
        };
        if buffer.is_empty() {
            if line.is_empty() {
                return Ok(None);
            }
            return Err(RigProtocolError::EndsInsideLine);
        }
        let (used, done) = match buffer.iter().position(|&b| b == b'\n') {
            Some(i) => (i + 1, true),
            None => (buffer.len(), false),
        };
        if line.len() + used > MAX_RIG_LINE_BYTES {
            return Err(RigProtocolError::LongLine);
        }
        line.extend_from_slice(&buffer[..used]);
        reader.consume(used);
        if done {
            line.pop();
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            return String::from_utf8(line).map(Some).map_err(|_| RigProtocolError::NotUtf8);
        }
    }
}

/// Up to 80 characters of a driver's line, control characters escaped, for messages.
fn printable(line: &str) -> String {
    line.chars().take(80).flat_map(char::escape_debug).collect()
}

/// One answer of a rig driver (a `FRAME` line and its bytes, or an `ERROR` line), or why it is
/// not one. The byte count is checked against [`MAX_RIG_FRAME_BYTES`] before anything is
/// allocated.
pub fn read_rig_answer(reader: &mut impl BufRead) -> Result<RigFrame, RigProtocolError> {
    let line = read_rig_line(reader)?.ok_or(RigProtocolError::Closed)?;
    if let Some(message) = line.strip_prefix("ERROR ") {
        return Err(RigProtocolError::Reports(printable(message)));
    }
    let fields: Vec<&str> = line.split(' ').collect();
    let parsed = match fields.as_slice() {
        ["FRAME", e, a, n] => e.parse::<usize>().ok().zip(a.parse::<usize>().ok()).zip(n.parse::<u64>().ok()),
        _ => None,
    };
    let Some(((e, a), n)) = parsed else {
        return Err(RigProtocolError::Garbage(printable(&line)));
    };
    if n == 0 || n > MAX_RIG_FRAME_BYTES {
        return Err(RigProtocolError::FrameSize(n));
    }
    let mut bytes = vec![0; n as usize];
    reader.read_exact(&mut bytes).map_err(|_| RigProtocolError::StoppedInFrame)?;
    Ok((e, a, bytes))
}

impl ViewSource for RigSource {
    fn name(&self) -> String {
        format!("rig `{}`", self.command)
    }

    fn frame_name(&self) -> String {
        format!("rig `{}` frame {}", self.command, self.frames.saturating_sub(1))
    }

    fn start(&mut self) -> Result<(Pose, Frame), SourceError> {
        self.request("CAPTURE\n", None)
    }

    fn step(&mut self, mv: Move) -> Result<(Pose, Frame), SourceError> {
        self.request(&format!("MOVE {} {}\n", mv.d_elevation, mv.d_azimuth), Some(mv))
    }
}

impl Drop for RigSource {
    /// Asks the driver to quit, gives it 200 ms, then ends its whole process group (the `sh -c`
    /// wrapper and whatever it started), on every exit path.
    fn drop(&mut self) {
        if let Some(mut stdin) = self.stdin.take() {
            let _ = stdin.write_all(b"QUIT\n");
        }
        for _ in 0..20 {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        #[cfg(unix)]
        if let Ok(pgid) = i32::try_from(self.child.id()) {
            // SAFETY: kill(2) with a negative pid signals the process group the driver leads
            // (made for it at spawn); it touches no memory.
            unsafe { libc::kill(-pgid, libc::SIGKILL) };
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::DynamicImage;

    /// Fuzz regressions (fuzz/regressions/frames-*-size-overflow.bin): PNM and PAM headers whose
    /// sizes overflow when multiplied, and PNG chunks claiming gigabytes, are errors; nothing is
    /// reserved for a claim.
    #[test]
    fn frame_headers_claiming_impossible_sizes_are_errors() {
        let headers: [&[u8]; 6] = [
            b"P4 9999999999999999 99999999999 ",
            b"P5 99999999999 99999999999 255 ",
            b"P6 4294967296 4294967296 255 ",
            b"P7\nWIDTH 9999999999999\nHEIGHT 99999999999\nDEPTH 1\nENDHDR\n",
            b"P5 60000 60000 255 ",
            b"\x89PNG\r\n\x1a\n\xff\xff\xff\xf0IDAT",
        ];
        for header in headers {
            let e = read_encoded_frame(&mut std::io::Cursor::new(header.to_vec())).unwrap_err().to_string();
            assert!(e.contains("too large") || e.contains("more than"), "{}: {e}", String::from_utf8_lossy(header));
        }
        // A PNG that never ends is cut at the limit, not read without end.
        let mut endless = b"\x89PNG\r\n\x1a\n".to_vec();
        let chunk = [&[0u8, 0x10, 0, 0][..], b"IDAT", &vec![0u8; 0x10_0000 + 4]].concat();
        while endless.len() as u64 <= MAX_STREAM_FRAME_BYTES {
            endless.extend_from_slice(&chunk);
        }
        let e = read_encoded_frame(&mut std::io::Cursor::new(endless)).unwrap_err().to_string();
        assert!(e.contains("more than"), "{e}");
    }

    #[test]
    fn rig_lines_are_bounded_and_frames_checked_before_allocating() {
        let mut long = std::io::Cursor::new(vec![b'x'; MAX_RIG_LINE_BYTES * 3]);
        assert!(read_rig_line(&mut long).unwrap_err().to_string().contains("longer than"));
        let mut crlf = std::io::Cursor::new(b"METAVIEW-RIG 1 5x6\r\nFRAME".to_vec());
        assert_eq!(read_rig_line(&mut crlf).unwrap().as_deref(), Some("METAVIEW-RIG 1 5x6"));
        assert!(read_rig_line(&mut crlf).unwrap_err().to_string().contains("ends inside a line"));
        assert_eq!(read_rig_line(&mut std::io::Cursor::new(Vec::new())).unwrap(), None);
        for claim in ["FRAME 2 0 1099511627776\n", "FRAME 2 0 0\n", "FRAME 2 0 99999999999999999999999\n"] {
            let e = read_rig_answer(&mut std::io::Cursor::new(claim.as_bytes().to_vec())).unwrap_err().to_string();
            assert!(e.contains("a frame of") || e.contains("garbage"), "{claim}: {e}");
        }
        let e = read_rig_answer(&mut std::io::Cursor::new(b"ERROR lens\x1b[2Jcap\n".to_vec())).unwrap_err().to_string();
        // A PNM header whose comment never ends is bounded too.
        let mut comment = b"P5 #".to_vec();
        comment.extend(std::iter::repeat_n(b'x', 10_000));
        let e2 = read_encoded_frame(&mut std::io::Cursor::new(comment)).unwrap_err().to_string();
        assert!(e2.contains("longer than"), "{e2}");
        assert!(e.contains("lens\\u{1b}[2Jcap"), "control characters are escaped: {e}");
    }

    #[test]
    fn a_raw_stream_splits_fixed_size_frames_and_names_a_short_one() {
        let grid = GridSpec::PAPER;
        let stream: Vec<u8> = (0..(6 * 4 * 2 + 5)).map(|i| i as u8).collect();
        let mut source = FrameStreamSource::raw(
            "test",
            Box::new(std::io::Cursor::new(stream)),
            grid,
            grid.pose(2, 0).unwrap(),
            6,
            4,
        );
        let (_, first) = source.start().unwrap();
        assert!(matches!(&first, Frame::Gray { width: 6, height: 4, pixels } if pixels[..3] == [0, 1, 2]));
        let (pose, second) = source.step(Move::new(0, 1)).unwrap();
        assert_eq!(pose, grid.pose(2, 1).unwrap());
        assert!(matches!(&second, Frame::Gray { pixels, .. } if pixels[0] == 24));
        let e = source.step(Move::new(0, 1)).unwrap_err().to_string();
        assert!(e.contains("frame 2") && e.contains("after 5 of 24 bytes"), "{e}");
    }

    fn encode(image: &DynamicImage, format: image::ImageFormat) -> Vec<u8> {
        let mut bytes = std::io::Cursor::new(Vec::new());
        image.write_to(&mut bytes, format).unwrap();
        bytes.into_inner()
    }

    #[test]
    fn splits_a_stream_of_mixed_frames() {
        let a =
            DynamicImage::ImageLuma8(image::GrayImage::from_fn(17, 9, |x, y| image::Luma([(x * 13 + y * 7) as u8])));
        let b = DynamicImage::ImageRgb8(image::RgbImage::from_fn(20, 20, |x, y| {
            image::Rgb([x as u8 * 12, y as u8 * 9, 0xFF])
        }));
        let frames = [
            encode(&a, image::ImageFormat::Png),
            encode(&b, image::ImageFormat::Jpeg),
            encode(&a, image::ImageFormat::Pnm),
        ];
        let stream: Vec<u8> = frames.concat();
        let mut reader = std::io::Cursor::new(stream);
        for (i, f) in frames.iter().enumerate() {
            let got = read_encoded_frame(&mut reader).unwrap_or_else(|e| panic!("frame {i}: {e} {:?}", &f[..12]));
            assert_eq!(got.as_ref(), Some(f), "frame {i}");
        }
        assert!(read_encoded_frame(&mut reader).unwrap().is_none());
        let mut truncated = std::io::Cursor::new(frames[0][..frames[0].len() - 3].to_vec());
        assert!(read_encoded_frame(&mut truncated).is_err());
        let mut garbage = std::io::Cursor::new(b"hello".to_vec());
        assert!(read_encoded_frame(&mut garbage).unwrap_err().to_string().contains("not a PNG"));
    }

    #[test]
    fn a_stream_source_names_the_bad_frame() {
        let a = DynamicImage::ImageLuma8(image::GrayImage::new(8, 8));
        let mut stream = encode(&a, image::ImageFormat::Png);
        stream.extend_from_slice(b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR garbage");
        let grid = GridSpec::PAPER;
        let mut source =
            FrameStreamSource::new("test", Box::new(std::io::Cursor::new(stream)), grid, grid.pose(2, 0).unwrap());
        assert_eq!(source.start().unwrap().0, grid.pose(2, 0).unwrap());
        let e = source.step(Move::new(1, -1)).unwrap_err();
        assert!(e.to_string().contains("frame 1"), "{e}");
    }

    /// A JPEG cut mid-scan inside a stream: closed with an EOI, the stream splits it and the
    /// decoder refuses it, the message naming its frame (as the recognizer names it, by
    /// `frame_name`); not closed, the next frame's SOI inside its scan is an error of that frame.
    #[test]
    fn a_stream_source_names_a_truncated_frame() {
        use crate::view::{frame_to_view, FrameError};
        let photo = DynamicImage::ImageRgb8(image::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, (x * y) as u8])
        }));
        let jpeg = encode(&photo, image::ImageFormat::Jpeg);
        let sos = jpeg.windows(2).position(|m| m == [0xFF, 0xDA]).unwrap();
        let cut = [&jpeg[..sos + (jpeg.len() - sos) / 2], &[0xFF, 0xD9][..]].concat();
        let stream = [jpeg.clone(), cut, jpeg.clone()].concat();
        let grid = GridSpec::PAPER;
        let mut source =
            FrameStreamSource::new("test", Box::new(std::io::Cursor::new(stream)), grid, grid.pose(2, 0).unwrap());
        let view = |source: &FrameStreamSource, frame: &Frame| {
            frame_to_view(frame, 32)
                .map_err(|e| SourceError { source_name: source.frame_name(), message: e.to_string() })
        };
        let (_, first) = source.start().unwrap();
        assert!(view(&source, &first).is_ok());
        let (_, second) = source.step(Move::new(0, 1)).unwrap();
        let e = view(&source, &second).unwrap_err().to_string();
        assert!(e.contains("test frame 1") && e.contains("a truncated JPEG frame"), "{e}");
        assert!(matches!(frame_to_view(&second, 32), Err(FrameError::Truncated { .. })));
        let (_, third) = source.step(Move::new(0, 1)).unwrap();
        assert!(view(&source, &third).is_ok(), "the stream goes on after the bad frame");
        // Cut and not closed: the next frame's start is found inside the scan.
        let open = [&jpeg[..sos + (jpeg.len() - sos) / 2], &jpeg[..]].concat();
        let mut source =
            FrameStreamSource::new("test", Box::new(std::io::Cursor::new(open)), grid, grid.pose(2, 0).unwrap());
        let e = source.start().unwrap_err().to_string();
        assert!(e.contains("test frame 0") && e.contains("SOI"), "{e}");
    }

    /// Whether a process whose command line contains `marker` is alive.
    fn alive(marker: &str) -> bool {
        std::process::Command::new("pgrep").args(["-f", marker]).output().is_ok_and(|o| o.status.success())
    }

    #[test]
    fn a_rig_driver_and_its_children_end_with_the_source() {
        let grid = GridSpec::PAPER;
        let t = Duration::from_millis(500);
        // A driver that greets wrongly and leaves a child behind.
        let e = RigSource::spawn("sleep 301.25 & echo nonsense; wait", grid, t).err().unwrap();
        assert!(e.to_string().contains("greeted `nonsense`"), "{e}");
        std::thread::sleep(Duration::from_millis(100));
        assert!(!alive("sleep 301.25"), "the driver's child outlived the failed source");
        // A driver that greets, then hangs in a child on the first request.
        let mut rig = RigSource::spawn("echo 'METAVIEW-RIG 1 5x6'; read line; sleep 302.5", grid, t).unwrap();
        assert!(rig.start().unwrap_err().to_string().contains("no answer"));
        assert!(alive("sleep 302.5"));
        drop(rig);
        std::thread::sleep(Duration::from_millis(100));
        assert!(!alive("sleep 302.5"), "a hung driver outlived the source");
    }

    #[test]
    fn rig_failures_are_errors() {
        let grid = GridSpec::PAPER;
        let t = Duration::from_millis(500);
        let e = RigSource::spawn("echo hello", grid, t).err().unwrap();
        assert!(e.to_string().contains("greeted `hello`"), "{e}");
        let e = RigSource::spawn("sleep 5", grid, t).err().unwrap();
        assert!(e.to_string().contains("no greeting"), "{e}");
        let mut rig = RigSource::spawn("echo 'METAVIEW-RIG 1 5x6'; read line; echo nonsense", grid, t).unwrap();
        assert!(rig.start().unwrap_err().to_string().contains("garbage"));
        let mut rig = RigSource::spawn("echo 'METAVIEW-RIG 1 5x6'; read line", grid, t).unwrap();
        assert!(rig.start().unwrap_err().to_string().contains("closed"));
        let mut rig = RigSource::spawn("echo 'METAVIEW-RIG 1 5x6'; read line; sleep 5", grid, t).unwrap();
        assert!(rig.start().unwrap_err().to_string().contains("no answer"));
    }
}
