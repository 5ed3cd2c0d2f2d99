//! What decoding a frame takes, measured by the counting allocator: a PNG's metadata (a
//! compressed ICC profile, a zTXt chunk, image data past the last row) that inflates to hundreds
//! of megabytes is never inflated, and a large frame takes about its centre square's pixels (one
//! byte each), not its decoded size. One test, so nothing else allocates while it measures.

use metaview_runtime::heap::CountingAllocator;
use metaview_runtime::view::decode_to_view;

#[path = "common/png_file.rs"]
mod png_file;
use png_file::{chunk, png_file};

#[global_allocator]
static HEAP: CountingAllocator = CountingAllocator::new();

/// Deflate bits, least significant first.
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn put(&mut self, v: u32, bits: u32) {
        self.acc |= (v as u64) << self.n;
        self.n += bits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code, most significant bit first.
    fn code(&mut self, code: u32, len: u32) {
        for i in (0..len).rev() {
            self.put((code >> i) & 1, 1);
        }
    }

    fn literal(&mut self, v: u8) {
        if v < 144 {
            self.code(0x30 + v as u32, 8);
        } else {
            self.code(0x190 + (v as u32 - 144), 9);
        }
    }
}

/// A zlib stream (fixed Huffman codes) of `literals` and then `zeros` zero bytes, the zeros as
/// 258-byte copies at distance 1 (13 bits each: about 1:160). `literals` must end with a zero.
fn zlib_bomb(literals: &[u8], zeros: u64) -> Vec<u8> {
    let mut bits = Bits { out: vec![0x78, 0x01], acc: 0, n: 0 };
    bits.put(1, 1);
    bits.put(1, 2);
    for &v in literals {
        bits.literal(v);
    }
    assert!(zeros == 0 || literals.last() == Some(&0));
    for _ in 0..zeros / 258 {
        bits.code(0xC5, 8); // length 258
        bits.code(0, 5); // distance 1
    }
    for _ in 0..zeros % 258 {
        bits.literal(0);
    }
    bits.code(0, 7); // end of block
    if bits.n > 0 {
        bits.put(0, 8 - bits.n);
    }
    // Adler-32 of the literals and the zeros.
    let (mut a, mut b) = (1u64, 0u64);
    for &x in literals {
        a = (a + x as u64) % 65521;
        b = (b + a) % 65521;
    }
    b = (b + a * (zeros % 65521)) % 65521;
    let mut out = bits.out;
    out.extend_from_slice(&(((b << 16) | a) as u32).to_be_bytes());
    out
}

fn png(width: u32, height: u32, depth: u8, before: &[Vec<u8>], idat: &[u8]) -> Vec<u8> {
    png_file(width, height, depth, 0, 0, before, idat)
}

/// The peak heap above what was live before, while `f` runs.
fn peak_of<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let live = HEAP.stats().live_bytes;
    HEAP.reset_peak();
    let out = f();
    (out, HEAP.stats().peak_bytes - live)
}

#[test]
fn a_frame_takes_what_its_pixels_need() {
    // 64 x 64 gray, its rows a gradient.
    let rows: Vec<u8> =
        (0..64u32).flat_map(|y| std::iter::once(0).chain((0..64).map(move |x| (x * 4 + y) as u8))).collect();
    let mut literals = rows.clone();
    literals.push(0);
    let plain = png(64, 64, 8, &[], &zlib_bomb(&rows, 0));
    let (want, plain_peak) = peak_of(|| decode_to_view(&plain, 32).unwrap());
    // A ~1 MB compressed ICC profile and zTXt chunk (each ~160 MB inflated), and ~1 MB of
    // image data past the last row (another ~160 MB).
    let zeros = 160 << 20;
    let icc = [&b"bomb\0\0"[..], &zlib_bomb(&[0], zeros)].concat();
    let ztxt = [&b"Comment\0\0"[..], &zlib_bomb(&[0], zeros)].concat();
    let excess = zlib_bomb(&literals, zeros);
    let bomb = png(64, 64, 8, &[chunk(b"iCCP", &icc), chunk(b"zTXt", &ztxt)], &excess);
    assert!(bomb.len() > 3 << 20, "{} bytes", bomb.len());
    let (got, bomb_peak) = peak_of(|| decode_to_view(&bomb, 32).unwrap());
    assert_eq!(got, want, "the metadata changes nothing");
    eprintln!("64x64 PNG: {plain_peak} bytes; with {} MB of bombs: {bomb_peak} bytes", bomb.len() >> 20);
    assert!(bomb_peak < 2 << 20, "a 64x64 frame with metadata bombs took {bomb_peak} bytes");

    // 8192 x 8192 16-bit gray (the largest square the limits allow): 128 MiB decoded, its
    // square 64 MiB of gray.
    let (side, row) = (8192u64, 1 + 8192 * 2);
    let big = png(8192, 8192, 16, &[], &zlib_bomb(&[0], side * row - 1));
    let (view, big_peak) = peak_of(|| decode_to_view(&big, 32).unwrap());
    assert!(view.iter().all(|&v| v == 0));
    eprintln!("8192x8192 16-bit PNG of {} MB: {big_peak} bytes", big.len() >> 20);
    assert!(big_peak < (64 << 20) + (4 << 20), "took {big_peak} bytes");
}
