//! A JPEG's structure and entropy-coded data, walked before it is decoded: `jpeg-decoder` fills a
//! scan that ends early (a frame cut mid-scan, or whose header claims more blocks than its data
//! holds) with zero bits and decodes it as if whole, so every scan is walked here, Huffman code by
//! Huffman code (no transform, no pixels), and a frame is refused unless every scan holds all of
//! its MCUs, every component is complete and an EOI marker ends it.
//!
//! Covered: baseline and extended sequential (SOF0, SOF1), progressive (SOF2, AC refinement
//! included) and lossless (SOF3) Huffman coding; the others (arithmetic, hierarchical) are refused,
//! as `jpeg-decoder` refuses them.

use super::FrameError;

/// How a frame's samples are coded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Process {
    Sequential,
    Progressive,
    Lossless,
}

/// What the walk learned of a whole, well-formed frame.
#[derive(Clone, Copy, Debug)]
pub(super) struct JpegFrame {
    pub precision: u8,
    pub width: u32,
    pub height: u32,
    pub components: usize,
    pub process: Process,
}

fn truncated(detail: String) -> FrameError {
    FrameError::Truncated { format: "JPEG", detail }
}

fn corrupt(detail: impl Into<String>) -> FrameError {
    FrameError::Corrupt { format: "JPEG", detail: detail.into() }
}

#[derive(Clone, Copy)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
}

/// A Huffman table: a 9-bit lookup for short codes, canonical ranges for the rest.
#[derive(Clone)]
struct Huffman {
    /// `(length << 8) | symbol` for each 9-bit prefix of a code of at most 9 bits, 0 otherwise.
    lookup: Vec<u16>,
    /// Per code length: the largest code (-1 if none), the first code, its index in `values`.
    maxcode: [i32; 17],
    mincode: [i32; 17],
    valptr: [usize; 17],
    values: Vec<u8>,
}

const LOOKUP_BITS: u32 = 9;

impl Huffman {
    fn new(counts: &[u8; 16], values: Vec<u8>) -> Result<Huffman, FrameError> {
        let mut lookup = vec![0u16; 1 << LOOKUP_BITS];
        let (mut maxcode, mut mincode, mut valptr) = ([-1i32; 17], [0i32; 17], [0usize; 17]);
        let (mut code, mut k) = (0u32, 0usize);
        for len in 1..=16u32 {
            let n = counts[len as usize - 1] as usize;
            if n > 0 {
                valptr[len as usize] = k;
                mincode[len as usize] = code as i32;
                for _ in 0..n {
                    // A code of `len` bits is below 2^len: checked before it indexes the lookup.
                    if code >= 1 << len {
                        return Err(corrupt("a Huffman table with more codes than its lengths allow"));
                    }
                    if len <= LOOKUP_BITS {
                        let shift = LOOKUP_BITS - len;
                        for fill in 0..1u32 << shift {
                            lookup[((code << shift) | fill) as usize] = ((len as u16) << 8) | values[k] as u16;
                        }
                    }
                    code += 1;
                    k += 1;
                }
                maxcode[len as usize] = code as i32 - 1;
            }
            code <<= 1;
        }
        Ok(Huffman { lookup, maxcode, mincode, valptr, values })
    }
}

/// The entropy-coded bytes of a scan as bits: `FF 00` is a stuffed `FF`; any other `FF xx` is a
/// marker, where the data ends. Bits past the end read as zeros when peeked, but cannot be
/// consumed: a code that needs them means the data ended early.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    acc: u64,
    n: u32,
    end: bool,
}

impl<'a> Bits<'a> {
    #[inline(always)]
    fn fill(&mut self) {
        while self.n <= 56 && !self.end {
            let Some(&b) = self.data.get(self.pos) else {
                self.end = true;
                break;
            };
            if b == 0xFF {
                if self.data.get(self.pos + 1) == Some(&0) {
                    self.pos += 2;
                } else {
                    self.end = true;
                    break;
                }
            } else {
                self.pos += 1;
            }
            self.acc |= (b as u64) << (56 - self.n);
            self.n += 8;
        }
    }

    #[inline(always)]
    fn peek16(&mut self) -> u32 {
        if self.n < 16 {
            self.fill();
        }
        (self.acc >> 48) as u32
    }

    #[inline(always)]
    fn consume(&mut self, k: u32) -> Result<(), ()> {
        if k > self.n {
            return Err(());
        }
        // Codes and extra bits are at most 16 bits, so the shift is in range.
        debug_assert!(k <= 16);
        self.acc <<= k;
        self.n -= k;
        Ok(())
    }

    #[inline(always)]
    fn bits(&mut self, k: u32) -> Result<u32, ()> {
        if k == 0 {
            return Ok(0);
        }
        if self.n < k {
            self.fill();
        }
        if k > self.n {
            return Err(());
        }
        let v = (self.acc >> (64 - k)) as u32;
        self.consume(k)?;
        Ok(v)
    }

    /// One Huffman-coded symbol; `Err(true)` for data that ends early, `Err(false)` for a code
    /// the table does not have.
    #[inline(always)]
    fn symbol(&mut self, table: &Huffman) -> Result<u8, bool> {
        let peek = self.peek16();
        let entry = table.lookup[(peek >> (16 - LOOKUP_BITS)) as usize];
        if entry != 0 {
            // A code of at most 9 bits: one lookup.
            self.consume((entry >> 8) as u32).map_err(|_| true)?;
            return Ok(entry as u8);
        }
        self.long_symbol(table, peek)
    }

    /// A code of 10 to 16 bits, by the canonical ranges.
    #[cold]
    #[inline(never)]
    fn long_symbol(&mut self, table: &Huffman, peek: u32) -> Result<u8, bool> {
        for len in LOOKUP_BITS + 1..=16 {
            let code = (peek >> (16 - len)) as i32;
            if code <= table.maxcode[len as usize] {
                let i = table.valptr[len as usize] + (code - table.mincode[len as usize]) as usize;
                let symbol = *table.values.get(i).ok_or(false)?;
                self.consume(len).map_err(|_| true)?;
                return Ok(symbol);
            }
        }
        Err(self.n < 16)
    }

    /// Drops what is left of the data and moves to the next marker: `(marker, position after
    /// it)`, or `None` at the end of the bytes.
    fn next_marker(&mut self) -> Option<(u8, usize)> {
        self.acc = 0;
        self.n = 0;
        let mut pos = self.pos;
        loop {
            if *self.data.get(pos)? != 0xFF {
                pos += 1;
                continue;
            }
            let mut p = pos + 1;
            while *self.data.get(p)? == 0xFF {
                p += 1;
            }
            if self.data[p] == 0 {
                pos = p + 1;
                continue;
            }
            return Some((self.data[p], p + 1));
        }
    }
}

/// A scan's header.
struct Scan {
    /// Indices into the frame's components, with their DC and AC table numbers.
    components: Vec<(usize, usize, usize)>,
    ss: usize,
    se: usize,
    ah: u8,
    al: u8,
}

/// Per-component state of a progressive frame: for each block, the coefficients that are nonzero
/// so far (for refinement scans).
struct History {
    nonzero: Vec<Vec<u64>>,
}

struct FrameState {
    precision: u8,
    width: usize,
    height: usize,
    components: Vec<Component>,
    process: Process,
    hmax: usize,
    vmax: usize,
}

impl FrameState {
    /// A component's size in units (8 x 8 blocks, or samples for lossless), without MCU padding.
    fn units(&self, c: &Component) -> (usize, usize) {
        let w = (self.width * c.h).div_ceil(self.hmax);
        let h = (self.height * c.v).div_ceil(self.vmax);
        match self.process {
            Process::Lossless => (w, h),
            _ => (w.div_ceil(8), h.div_ceil(8)),
        }
    }

    /// MCUs of an interleaved scan, across and down.
    fn mcus(&self) -> (usize, usize) {
        let unit = if self.process == Process::Lossless { 1 } else { 8 };
        (self.width.div_ceil(unit * self.hmax), self.height.div_ceil(unit * self.vmax))
    }
}

/// Walks a whole JPEG: its marker segments, every scan's entropy-coded data, and its EOI.
pub(super) fn check_jpeg(bytes: &[u8]) -> Result<JpegFrame, FrameError> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return Err(corrupt("no SOI marker"));
    }
    let mut pos = 2;
    let mut frame: Option<FrameState> = None;
    let mut dc: [Option<Huffman>; 4] = Default::default();
    let mut ac: [Option<Huffman>; 4] = Default::default();
    let mut restart_interval = 0usize;
    let mut history = History { nonzero: Vec::new() };
    // Sequential and lossless: components seen in a scan; progressive: coefficients finished.
    let mut finished: Vec<u64> = Vec::new();
    let mut scans = 0usize;
    loop {
        // The next marker: FF (fill FFs) code. Bytes between segments are tolerated, as
        // jpeg-decoder and libjpeg tolerate them.
        let mut bits = Bits { data: bytes, pos, acc: 0, n: 0, end: true };
        let Some((marker, after)) = bits.next_marker() else {
            return Err(truncated(if scans == 0 {
                "the data ends before the first scan".into()
            } else {
                format!("the data ends after {scans} scans, without an EOI marker")
            }));
        };
        pos = after;
        match marker {
            0xD9 => break,
            0xD0..=0xD7 | 0x01 => continue,
            0xD8 => return Err(corrupt("a second SOI marker inside the frame")),
            _ => {}
        }
        let length = match bytes.get(pos..pos + 2) {
            Some(l) => u16::from_be_bytes([l[0], l[1]]) as usize,
            None => return Err(truncated(format!("the data ends inside the segment of marker {marker:02X}"))),
        };
        if length < 2 {
            return Err(corrupt(format!("marker {marker:02X} has a segment of length {length}")));
        }
        let segment = bytes
            .get(pos + 2..pos + length)
            .ok_or_else(|| truncated(format!("the data ends inside the segment of marker {marker:02X}")))?;
        pos += length;
        match marker {
            0xC0..=0xC3 => {
                if frame.is_some() {
                    return Err(corrupt("a second frame header"));
                }
                let f = parse_sof(marker, segment)?;
                finished = vec![0; f.components.len()];
                if f.process == Process::Progressive {
                    history.nonzero = f
                        .components
                        .iter()
                        .map(|c| {
                            let (w, h) = f.units(c);
                            vec![0u64; w * h]
                        })
                        .collect();
                }
                frame = Some(f);
            }
            0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err(FrameError::Decode("hierarchical or arithmetic-coded JPEG frames are not supported".into()))
            }
            0xCC => return Err(FrameError::Decode("arithmetic-coded JPEG frames are not supported".into())),
            0xC4 => parse_dht(segment, &mut dc, &mut ac)?,
            0xDD => {
                if segment.len() != 2 {
                    return Err(corrupt("a DRI segment of the wrong length"));
                }
                restart_interval = u16::from_be_bytes([segment[0], segment[1]]) as usize;
            }
            0xDC => return Err(FrameError::Decode("JPEG frames with a DNL marker are not supported".into())),
            0xDA => {
                let f = frame.as_ref().ok_or_else(|| corrupt("a scan before the frame header"))?;
                let scan = parse_sos(segment, f)?;
                let mut bits = Bits { data: bytes, pos, acc: 0, n: 0, end: false };
                walk_scan(&mut bits, f, &scan, &dc, &ac, restart_interval, &mut history).map_err(|e| match e {
                    Walk::Short { mcu, of } => truncated(format!(
                        "scan {scans}'s entropy-coded data ends inside MCU {mcu} of {of} (a frame cut mid-scan, \
                         or a header that claims more than the data holds)"
                    )),
                    Walk::Bad(detail) => corrupt(format!("scan {scans}: {detail}")),
                })?;
                for &(c, _, _) in &scan.components {
                    finished[c] |= match f.process {
                        Process::Progressive if scan.al == 0 => (u64::MAX >> (63 - scan.se)) & (u64::MAX << scan.ss),
                        Process::Progressive => 0,
                        _ => u64::MAX,
                    };
                }
                scans += 1;
                // The scan's data ends at the next marker; the loop finds it.
                pos = bits.pos;
            }
            _ => {}
        }
    }
    let f = frame.ok_or_else(|| corrupt("no frame header before EOI"))?;
    if let Some(c) = finished.iter().position(|&m| m != u64::MAX) {
        return Err(truncated(format!(
            "component {} is incomplete at EOI (its scans are missing or end early)",
            f.components[c].id
        )));
    }
    Ok(JpegFrame {
        precision: f.precision,
        width: f.width as u32,
        height: f.height as u32,
        components: f.components.len(),
        process: f.process,
    })
}

fn parse_sof(marker: u8, s: &[u8]) -> Result<FrameState, FrameError> {
    if s.len() < 6 {
        return Err(corrupt("a short frame header"));
    }
    let precision = s[0];
    let height = u16::from_be_bytes([s[1], s[2]]) as usize;
    let width = u16::from_be_bytes([s[3], s[4]]) as usize;
    let count = s[5] as usize;
    if s.len() != 6 + 3 * count {
        return Err(corrupt("a frame header of the wrong length"));
    }
    if !matches!(count, 1 | 3 | 4) {
        return Err(FrameError::Decode(format!("JPEG frames of {count} components are not supported")));
    }
    let process = match marker {
        0xC2 => Process::Progressive,
        0xC3 => Process::Lossless,
        _ => Process::Sequential,
    };
    let components: Vec<Component> = s[6..]
        .chunks_exact(3)
        .map(|c| Component { id: c[0], h: (c[1] >> 4) as usize, v: (c[1] & 15) as usize })
        .collect();
    if components.iter().any(|c| !(1..=4).contains(&c.h) || !(1..=4).contains(&c.v)) {
        return Err(corrupt("a component sampling factor outside 1 to 4"));
    }
    let hmax = components.iter().map(|c| c.h).max().unwrap_or(1);
    let vmax = components.iter().map(|c| c.v).max().unwrap_or(1);
    // The dimensions are checked against the limits before anything is sized by them.
    super::check_dimensions(width as u32, height as u32)?;
    Ok(FrameState { precision, width, height, components, process, hmax, vmax })
}

/// A scan that names a Huffman table no DHT defined (refused at the scan's start as well).
fn undefined_table() -> Walk {
    Walk::Bad("a scan uses a Huffman table that was not defined".into())
}

fn parse_dht(mut s: &[u8], dc: &mut [Option<Huffman>; 4], ac: &mut [Option<Huffman>; 4]) -> Result<(), FrameError> {
    while !s.is_empty() {
        if s.len() < 17 {
            return Err(corrupt("a short Huffman table"));
        }
        let (class, id) = ((s[0] >> 4) as usize, (s[0] & 15) as usize);
        if class > 1 || id > 3 {
            return Err(corrupt("a Huffman table of an unknown class or number"));
        }
        let counts: [u8; 16] =
            s.get(1..17).and_then(|c| c.try_into().ok()).ok_or_else(|| corrupt("a short Huffman table"))?;
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let values = s.get(17..17 + total).ok_or_else(|| corrupt("a short Huffman table"))?.to_vec();
        let table = Huffman::new(&counts, values)?;
        if class == 0 {
            dc[id] = Some(table);
        } else {
            ac[id] = Some(table);
        }
        s = &s[17 + total..];
    }
    Ok(())
}

fn parse_sos(s: &[u8], f: &FrameState) -> Result<Scan, FrameError> {
    let count = *s.first().ok_or_else(|| corrupt("an empty scan header"))? as usize;
    if count == 0 || count > 4 || s.len() != 4 + 2 * count {
        return Err(corrupt("a scan header of the wrong length"));
    }
    let mut components = Vec::with_capacity(count);
    for c in s[1..1 + 2 * count].chunks_exact(2) {
        let index = f
            .components
            .iter()
            .position(|fc| fc.id == c[0])
            .ok_or_else(|| corrupt(format!("a scan of component {} that the frame does not have", c[0])))?;
        components.push((index, (c[1] >> 4) as usize, (c[1] & 15) as usize));
    }
    let tail = &s[1 + 2 * count..];
    let (ss, se, ah, al) = (tail[0] as usize, tail[1] as usize, tail[2] >> 4, tail[2] & 15);
    if f.process == Process::Progressive && (ss > se || se > 63 || (ss == 0 && se != 0) || (ss > 0 && count != 1)) {
        return Err(corrupt("a progressive scan with an invalid spectral selection"));
    }
    if components.iter().any(|&(_, d, a)| d > 3 || a > 3) {
        return Err(corrupt("a scan naming a Huffman table above 3"));
    }
    Ok(Scan { components, ss, se, ah, al })
}

/// Why a scan walk stopped.
enum Walk {
    /// The data ended inside MCU `mcu` of `of`.
    Short {
        mcu: usize,
        of: usize,
    },
    Bad(String),
}

fn walk_scan(
    bits: &mut Bits,
    f: &FrameState,
    scan: &Scan,
    dc: &[Option<Huffman>; 4],
    ac: &[Option<Huffman>; 4],
    restart_interval: usize,
    history: &mut History,
) -> Result<(), Walk> {
    let interleaved = scan.components.len() > 1;
    // Units of each MCU: (component, unit column, unit row) offsets.
    let (mcus_x, mcus_y) = if interleaved { f.mcus() } else { f.units(&f.components[scan.components[0].0]) };
    let total = mcus_x * mcus_y;
    let needs_dc = f.process != Process::Progressive || (scan.ss == 0 && scan.ah == 0);
    let needs_ac = f.process == Process::Sequential || (f.process == Process::Progressive && scan.ss > 0);
    for &(_, d, a) in &scan.components {
        if needs_dc && dc[d].is_none() {
            return Err(Walk::Bad(format!("it uses DC Huffman table {d}, which is not defined")));
        }
        if needs_ac && ac[a].is_none() {
            return Err(Walk::Bad(format!("it uses AC Huffman table {a}, which is not defined")));
        }
    }
    let mut eobrun = 0u32;
    for mcu in 0..total {
        if restart_interval > 0 && mcu > 0 && mcu % restart_interval == 0 {
            match bits.next_marker() {
                Some((0xD0..=0xD7, after)) => {
                    bits.pos = after;
                    bits.end = false;
                    eobrun = 0;
                }
                _ => return Err(Walk::Short { mcu, of: total }),
            }
        }
        let short = |()| Walk::Short { mcu, of: total };
        let sym = |bits: &mut Bits, table: &Huffman| {
            bits.symbol(table).map_err(|end| {
                if end {
                    Walk::Short { mcu, of: total }
                } else {
                    Walk::Bad(format!("a Huffman code its table does not have, in MCU {mcu} of {total}"))
                }
            })
        };
        for &(c, d, a) in &scan.components {
            let comp = &f.components[c];
            let units = if interleaved { comp.h * comp.v } else { 1 };
            for u in 0..units {
                match f.process {
                    Process::Lossless => {
                        let s = sym(bits, dc[d].as_ref().ok_or_else(undefined_table)?)? as u32;
                        if s > 16 {
                            return Err(Walk::Bad(format!("a difference category of {s}")));
                        }
                        if s < 16 {
                            bits.bits(s).map_err(short)?;
                        }
                    }
                    Process::Sequential => {
                        let s = sym(bits, dc[d].as_ref().ok_or_else(undefined_table)?)? as u32;
                        if s > 16 {
                            return Err(Walk::Bad(format!("a DC category of {s}")));
                        }
                        bits.bits(s).map_err(short)?;
                        let table = ac[a].as_ref().ok_or_else(undefined_table)?;
                        let mut k = 1;
                        while k < 64 {
                            let rs = sym(bits, table)?;
                            let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
                            if s == 0 {
                                if r == 15 {
                                    k += 16;
                                    continue;
                                }
                                break;
                            }
                            k += r;
                            if k > 63 {
                                return Err(Walk::Bad("AC coefficients past the block's end".into()));
                            }
                            bits.bits(s).map_err(short)?;
                            k += 1;
                        }
                    }
                    Process::Progressive if scan.ss == 0 => {
                        if scan.ah == 0 {
                            let s = sym(bits, dc[d].as_ref().ok_or_else(undefined_table)?)? as u32;
                            if s > 16 {
                                return Err(Walk::Bad(format!("a DC category of {s}")));
                            }
                            bits.bits(s).map_err(short)?;
                        } else {
                            bits.bits(1).map_err(short)?;
                        }
                    }
                    Process::Progressive => {
                        // Non-interleaved: one block an MCU, row-major over the component.
                        let _ = u;
                        let nonzero = &mut history.nonzero[c][mcu];
                        let table = ac[a].as_ref().ok_or_else(undefined_table)?;
                        let (ss, se) = (scan.ss, scan.se);
                        if scan.ah == 0 {
                            if eobrun > 0 {
                                eobrun -= 1;
                                continue;
                            }
                            let mut k = ss;
                            while k <= se {
                                let rs = sym(bits, table)?;
                                let (r, s) = ((rs >> 4) as u32, (rs & 15) as u32);
                                if s == 0 {
                                    if r < 15 {
                                        eobrun = (1 << r) - 1;
                                        if r > 0 {
                                            eobrun += bits.bits(r).map_err(short)?;
                                        }
                                        break;
                                    }
                                    k += 16;
                                    continue;
                                }
                                k += r as usize;
                                if k > se {
                                    return Err(Walk::Bad("AC coefficients past the band's end".into()));
                                }
                                bits.bits(s).map_err(short)?;
                                *nonzero |= 1 << k;
                                k += 1;
                            }
                        } else {
                            let mut k = ss;
                            if eobrun == 0 {
                                while k <= se {
                                    let rs = sym(bits, table)?;
                                    let (mut r, s) = ((rs >> 4) as i32, (rs & 15) as u32);
                                    if s != 0 {
                                        if s != 1 {
                                            return Err(Walk::Bad("a refinement of magnitude above 1".into()));
                                        }
                                        bits.bits(1).map_err(short)?;
                                    } else if r != 15 {
                                        eobrun = 1 << r;
                                        if r > 0 {
                                            eobrun += bits.bits(r as u32).map_err(short)?;
                                        }
                                        break;
                                    }
                                    loop {
                                        if *nonzero & (1 << k) != 0 {
                                            bits.bits(1).map_err(short)?;
                                        } else {
                                            r -= 1;
                                            if r < 0 {
                                                break;
                                            }
                                        }
                                        k += 1;
                                        if k > se {
                                            break;
                                        }
                                    }
                                    if s != 0 {
                                        if k > se {
                                            return Err(Walk::Bad("a new coefficient past the band's end".into()));
                                        }
                                        *nonzero |= 1 << k;
                                    }
                                    k += 1;
                                }
                            }
                            if eobrun > 0 {
                                while k <= se {
                                    if *nonzero & (1 << k) != 0 {
                                        bits.bits(1).map_err(short)?;
                                    }
                                    k += 1;
                                }
                                eobrun -= 1;
                            }
                        }
                    }
                }
            }
        }
    }
    // The scan ends at a marker: the loop of `check_jpeg` looks for it from here.
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_huffman_table_with_more_codes_than_its_lengths_allow_is_refused() {
        // Three codes of one bit (two fit): the third would index past the 9-bit lookup.
        let mut counts = [0u8; 16];
        counts[0] = 3;
        assert!(Huffman::new(&counts, vec![0, 1, 2]).is_err());
        // Two of one bit and one of two bits (0, 1 and then 100... does not fit either).
        counts[0] = 2;
        counts[1] = 1;
        assert!(Huffman::new(&counts, vec![0, 1, 2]).is_err());
        // One of one bit, two of two bits: 0, 10, 11, a full table.
        counts[0] = 1;
        counts[1] = 2;
        assert!(Huffman::new(&counts, vec![0, 1, 2]).is_ok());
    }
}
