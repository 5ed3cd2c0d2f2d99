//! The native weights file (`perception.weights`): the exported perception step as one flat,
//! checksummed array of little-endian 32-bit words, laid out for the kernels, so a device can
//! run it straight from flash with nothing to parse but a header.
//!
//! | words | content |
//! |---|---|
//! | 0 | magic `MVWT` ([`WEIGHTS_MAGIC`]) |
//! | 1 | format version ([`WEIGHTS_VERSION`]) |
//! | 2 | element type: 0 = f32 |
//! | 3..=9 | the [`Architecture`]: image side S, blocks B, filters F, moves M, move embedding E, fusion U, hidden H |
//! | 10 | payload word count P |
//! | 11..11+P | the payload, tensors in [`TENSOR_ORDER`], f32 |
//! | 11+P | CRC-32 (IEEE) of the bytes of every word before it |
//!
//! The payload's tensors (dotted names as in the checkpoint and the ONNX initializers;
//! BatchNorm folded into the convolutions exactly as in `perception.onnx`):
//! - `encoder.{i}.conv.weight`, then `encoder.{i}.conv.bias` `[F]`, for each block i: block 0
//!   (C_in = 1) as `[3][3][1][F]` (ky, kx, input channel, output channel) for the direct kernel;
//!   every later block (C_in = F) in the Winograd F(2x2, 3x3) domain, `[16][C_in][F]`, the
//!   transformed filter `U = G g Gᵀ` ([`winograd_filter`]) position by position;
//! - `move_embedding.weight` `[M][E]` (one row per move: the one-hot input picks a row), then
//!   `move_embedding.bias` `[E]`;
//! - `fusion.weight` `[U][D]` with `D = F * (S / 2^B)^2 + E`: the columns take the pooled features
//!   channels-last, `(y, x, c)`, then the move embedding; `fusion.bias` `[U]`;
//! - `gru.input.weight` `[3H][U]`, `gru.input.bias` `[3H]`, `gru.hidden.weight` `[3H][H]`,
//!   `gru.hidden.bias` `[3H]` (gate rows r, z, n);
//! - `policy.weight` `[M][H]`, `policy.bias` `[M]`.

/// `MVWT`, little-endian.
pub const WEIGHTS_MAGIC: u32 = u32::from_le_bytes(*b"MVWT");
/// The weights format version this build reads and writes.
pub const WEIGHTS_VERSION: u32 = 1;
/// Element type code of f32 payloads.
pub const DTYPE_F32: u32 = 0;
/// Words before the payload.
pub const HEADER_WORDS: usize = 11;
/// Winograd F(2x2, 3x3) tiles transformed and multiplied together (the scratch is sized for
/// this many).
pub const WINOGRAD_TILES: usize = 4;
/// Most convolution blocks an architecture may have.
pub const MAX_BLOCKS: usize = 8;
/// Largest image side, filter count, width of a dense layer, or move count a file may claim.
pub const MAX_DIMENSION: usize = 4096;

/// The payload's tensors, in order (`encoder.{i}` repeats for every block).
pub const TENSOR_ORDER: [&str; 12] = [
    "encoder.{i}.conv.weight",
    "encoder.{i}.conv.bias",
    "move_embedding.weight",
    "move_embedding.bias",
    "fusion.weight",
    "fusion.bias",
    "gru.input.weight",
    "gru.input.bias",
    "gru.hidden.weight",
    "gru.hidden.bias",
    "policy.weight",
    "policy.bias",
];

/// Why a weights file was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WeightsError {
    #[error("{0} words is shorter than the header")]
    TooShort(usize),
    #[error("not a MetaView weights file (bad magic)")]
    Magic,
    #[error("weights format version {0} is not supported (this build reads version {WEIGHTS_VERSION})")]
    Version(u32),
    #[error("element type {0} is not supported (0 = f32)")]
    Dtype(u32),
    #[error("invalid architecture: {0}")]
    Architecture(&'static str),
    #[error("the file has {found} words, its header implies {expected}")]
    Length { expected: usize, found: usize },
    #[error("checksum mismatch: stored {stored:#010x}, computed {computed:#010x} (corrupt file?)")]
    Checksum { stored: u32, computed: u32 },
    #[error("the bytes are not 4-byte aligned, or their length is not a multiple of 4")]
    Misaligned,
    #[error("this target is big-endian: load the file word by word instead")]
    BigEndian,
}

/// The perception step's shape: Conv4-style encoder, move embedding, fusion, GRU, policy head.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Architecture {
    /// Side S of the square input view.
    pub image: usize,
    /// Convolution blocks B (conv3x3 pad 1 + bias + ReLU + max-pool 2x2).
    pub blocks: usize,
    /// Filters F of every block.
    pub filters: usize,
    /// Moves M (the one-hot previous move, and the policy's logits).
    pub moves: usize,
    /// Move embedding width E.
    pub move_embedding: usize,
    /// Fusion layer width U.
    pub fusion: usize,
    /// GRU state size H.
    pub hidden: usize,
}

/// Where each tensor starts in the file's words.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub conv_weight: [usize; MAX_BLOCKS],
    pub conv_bias: [usize; MAX_BLOCKS],
    pub embedding_weight: usize,
    pub embedding_bias: usize,
    pub fusion_weight: usize,
    pub fusion_bias: usize,
    pub gru_input_weight: usize,
    pub gru_input_bias: usize,
    pub gru_hidden_weight: usize,
    pub gru_hidden_bias: usize,
    pub policy_weight: usize,
    pub policy_bias: usize,
    /// Payload words.
    pub payload: usize,
}

fn mul(a: usize, b: usize) -> Result<usize, WeightsError> {
    a.checked_mul(b).ok_or(WeightsError::Architecture("sizes overflow"))
}

fn add(a: usize, b: usize) -> Result<usize, WeightsError> {
    a.checked_add(b).ok_or(WeightsError::Architecture("sizes overflow"))
}

impl Architecture {
    /// The shipped model's: 32 x 32 views, four blocks of 32 filters, 25 moves, embedding 64,
    /// fusion 256, state 256.
    pub const PAPER: Architecture =
        Architecture { image: 32, blocks: 4, filters: 32, moves: 25, move_embedding: 64, fusion: 256, hidden: 256 };

    /// Checks every field against the format's limits: positive, at most [`MAX_DIMENSION`],
    /// `1..=MAX_BLOCKS` blocks, and S divisible by `2^B`.
    pub fn validate(&self) -> Result<(), WeightsError> {
        let dims = [self.image, self.filters, self.moves, self.move_embedding, self.fusion, self.hidden];
        if dims.iter().any(|&d| d == 0 || d > MAX_DIMENSION) {
            return Err(WeightsError::Architecture("every dimension must be in 1..=4096"));
        }
        if self.blocks == 0 || self.blocks > MAX_BLOCKS {
            return Err(WeightsError::Architecture("blocks must be in 1..=8"));
        }
        if self.image % (1 << self.blocks) != 0 {
            return Err(WeightsError::Architecture("the image side must be divisible by 2^blocks"));
        }
        Ok(())
    }

    /// Side of block `i`'s input (`S / 2^i`).
    pub const fn side(&self, block: usize) -> usize {
        self.image >> block
    }

    /// Input channels of block `i`.
    pub const fn channels_in(&self, block: usize) -> usize {
        if block == 0 {
            1
        } else {
            self.filters
        }
    }

    /// Values of block `i`'s stored filter: `9 C_in F` (direct, block 0) or `16 C_in F`
    /// (Winograd domain, later blocks).
    pub fn conv_weight_len(&self, block: usize) -> Result<usize, WeightsError> {
        let taps = if block == 0 { 9 } else { 16 };
        mul(mul(taps, self.channels_in(block))?, self.filters)
    }

    /// Pooled feature values after the last block (`F * (S / 2^B)^2`).
    pub const fn features(&self) -> usize {
        self.filters * self.side(self.blocks) * self.side(self.blocks)
    }

    /// The fusion layer's input width D (features, then the move embedding).
    pub const fn fusion_input(&self) -> usize {
        self.features() + self.move_embedding
    }

    /// Tensor offsets (from the start of the file) and the payload size, with checked arithmetic.
    pub fn layout(&self) -> Result<Layout, WeightsError> {
        self.validate()?;
        let mut at = HEADER_WORDS;
        let mut take = |n: usize| -> Result<usize, WeightsError> {
            let start = at;
            at = add(at, n)?;
            Ok(start)
        };
        let (f, h) = (self.filters, self.hidden);
        let mut conv_weight = [0; MAX_BLOCKS];
        let mut conv_bias = [0; MAX_BLOCKS];
        for i in 0..self.blocks {
            conv_weight[i] = take(self.conv_weight_len(i)?)?;
            conv_bias[i] = take(f)?;
        }
        let embedding_weight = take(mul(self.moves, self.move_embedding)?)?;
        let embedding_bias = take(self.move_embedding)?;
        let fusion_weight = take(mul(self.fusion, self.fusion_input())?)?;
        let fusion_bias = take(self.fusion)?;
        let gates = mul(3, h)?;
        let gru_input_weight = take(mul(gates, self.fusion)?)?;
        let gru_input_bias = take(gates)?;
        let gru_hidden_weight = take(mul(gates, h)?)?;
        let gru_hidden_bias = take(gates)?;
        let policy_weight = take(mul(self.moves, h)?)?;
        let policy_bias = take(self.moves)?;
        let payload = take(0)? - HEADER_WORDS;
        Ok(Layout {
            conv_weight,
            conv_bias,
            embedding_weight,
            embedding_bias,
            fusion_weight,
            fusion_bias,
            gru_input_weight,
            gru_input_bias,
            gru_hidden_weight,
            gru_hidden_bias,
            policy_weight,
            policy_bias,
            payload,
        })
    }

    /// Words of the whole file: header, payload, checksum.
    pub fn file_words(&self) -> Result<usize, WeightsError> {
        add(add(HEADER_WORDS, self.layout()?.payload)?, 1)
    }

    /// The activation arena's three regions (f32 values): two ping-pong buffers and the
    /// Winograd scratch. Block `i` reads buffer `i % 2` and writes its pooled output into the
    /// other, channels-last (block 0's input, the view, zero-padded by one pixel for the direct
    /// kernel; the Winograd blocks treat the border as zero themselves); the last block writes
    /// the features, followed by the move embedding; the dense layers (fusion, both GRU
    /// projections, the new state) then use the other buffer. The scratch holds the transformed
    /// inputs and products of [`WINOGRAD_TILES`] tiles.
    pub const fn buffers(&self) -> [usize; 3] {
        let mut len = [0usize; 3];
        len[0] = (self.image + 2) * (self.image + 2);
        let mut i = 0;
        while i < self.blocks {
            let out = self.side(i + 1);
            let size =
                if i + 1 == self.blocks { self.features() + self.move_embedding } else { out * out * self.filters };
            let b = (i + 1) % 2;
            if size > len[b] {
                len[b] = size;
            }
            i += 1;
        }
        let dense = self.fusion + 7 * self.hidden;
        let b = (self.blocks + 1) % 2;
        if dense > len[b] {
            len[b] = dense;
        }
        len[2] = if self.blocks > 1 { 16 * WINOGRAD_TILES * 2 * self.filters } else { 0 };
        len
    }

    /// The activation arena the engine needs, in f32 values ([`Architecture::buffers`] summed).
    /// Call [`Architecture::validate`] first: on unchecked, absurd dimensions this overflows.
    pub const fn arena_len(&self) -> usize {
        let b = self.buffers();
        b[0] + b[1] + b[2]
    }

    /// Multiply-adds of one glimpse as direct convolution and matrix-vector products: the
    /// count the benchmark's arithmetic floor is taken for.
    pub const fn macs(&self) -> usize {
        let mut total = 0;
        let mut i = 0;
        while i < self.blocks {
            let s = self.side(i);
            total += s * s * 9 * self.channels_in(i) * self.filters;
            i += 1;
        }
        total
            + self.fusion * self.fusion_input()
            + 3 * self.hidden * (self.fusion + self.hidden)
            + self.moves * self.hidden
    }

    /// Multiply-adds the engine executes: the Winograd blocks multiply 16 values per 2x2 outputs
    /// where direct convolution multiplies 36 (the transforms' additions not counted).
    pub const fn executed_macs(&self) -> usize {
        let mut saved = 0;
        let mut i = 1;
        while i < self.blocks {
            let s = self.side(i);
            saved += s * s * self.channels_in(i) * self.filters * (36 - 16) / 4;
            i += 1;
        }
        self.macs() - saved
    }
}

/// The Winograd F(2x2, 3x3) transform of a 3x3 filter `g` (row-major): `U = G g Gᵀ`, 4x4
/// row-major, with `G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]`; computed
/// in f64 and rounded once.
pub fn winograd_filter(g: &[f32; 9]) -> [f32; 16] {
    const G: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
    let mut gg = [[0f64; 3]; 4];
    for (r, row) in G.iter().enumerate() {
        for c in 0..3 {
            gg[r][c] = (0..3).map(|k| row[k] * g[k * 3 + c] as f64).sum();
        }
    }
    let mut u = [0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            u[r * 4 + c] = (0..3).map(|k| gg[r][k] * G[c][k]).sum::<f64>() as f32;
        }
    }
    u
}

/// The CRC-32 (IEEE 802.3, reflected, as zlib's) table.
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut n = 0;
    while n < 256 {
        let mut c = n as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        table[n] = c;
        n += 1;
    }
    table
};

/// CRC-32 state: feed bytes with [`Crc32::update`], read with [`Crc32::finish`].
#[derive(Clone, Copy, Debug)]
pub struct Crc32(u32);

impl Crc32 {
    pub const fn new() -> Crc32 {
        Crc32(0xFFFF_FFFF)
    }

    pub fn update(&mut self, bytes: &[u8]) {
        let mut c = self.0;
        for &b in bytes {
            c = CRC_TABLE[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
        }
        self.0 = c;
    }

    pub const fn finish(&self) -> u32 {
        self.0 ^ 0xFFFF_FFFF
    }
}

impl Default for Crc32 {
    fn default() -> Self {
        Crc32::new()
    }
}

/// The CRC-32 of words, taken over their little-endian bytes.
pub fn crc32_words(words: &[f32]) -> u32 {
    let mut crc = Crc32::new();
    for w in words {
        crc.update(&w.to_bits().to_le_bytes());
    }
    crc.finish()
}

/// Reads the header of a file's words: checks magic, version and element type, and returns the
/// architecture and layout (before the length and checksum checks of
/// [`super::NativeModel::new`]).
pub fn read_header(words: &[f32]) -> Result<(Architecture, Layout), WeightsError> {
    if words.len() < HEADER_WORDS + 1 {
        return Err(WeightsError::TooShort(words.len()));
    }
    let word = |i: usize| words[i].to_bits();
    if word(0) != WEIGHTS_MAGIC {
        return Err(WeightsError::Magic);
    }
    if word(1) != WEIGHTS_VERSION {
        return Err(WeightsError::Version(word(1)));
    }
    if word(2) != DTYPE_F32 {
        return Err(WeightsError::Dtype(word(2)));
    }
    let dim = |i: usize| word(i) as usize;
    let arch = Architecture {
        image: dim(3),
        blocks: dim(4),
        filters: dim(5),
        moves: dim(6),
        move_embedding: dim(7),
        fusion: dim(8),
        hidden: dim(9),
    };
    let layout = arch.layout()?;
    if dim(10) != layout.payload {
        return Err(WeightsError::Length { expected: HEADER_WORDS + layout.payload + 1, found: words.len() });
    }
    Ok((arch, layout))
}

/// The header words of a file for `arch` (the writer's half of [`read_header`]).
pub fn header_words(arch: &Architecture) -> Result<[u32; HEADER_WORDS], WeightsError> {
    let layout = arch.layout()?;
    let as_word = |d: usize| d as u32;
    Ok([
        WEIGHTS_MAGIC,
        WEIGHTS_VERSION,
        DTYPE_F32,
        as_word(arch.image),
        as_word(arch.blocks),
        as_word(arch.filters),
        as_word(arch.moves),
        as_word(arch.move_embedding),
        as_word(arch.fusion),
        as_word(arch.hidden),
        as_word(layout.payload),
    ])
}

/// A weights file held in memory as bytes (flash, `include_bytes!`) viewed as words without a
/// copy: the bytes must be 4-byte aligned, a whole number of words, and the target little-endian.
pub fn words_from_le_bytes(bytes: &[u8]) -> Result<&[f32], WeightsError> {
    if cfg!(target_endian = "big") {
        return Err(WeightsError::BigEndian);
    }
    if bytes.len() % 4 != 0 || (bytes.as_ptr() as usize) % core::mem::align_of::<f32>() != 0 {
        return Err(WeightsError::Misaligned);
    }
    // SAFETY: the pointer is aligned for f32 and the length is a whole number of f32 values in
    // the same allocation; every bit pattern is a valid f32, and the bytes stay borrowed.
    Ok(unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), bytes.len() / 4) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_arena_fits_in_64_kib() {
        let arch = Architecture::PAPER;
        arch.validate().unwrap();
        assert_eq!(arch.buffers(), [2048, 8192, 4096]);
        assert!(arch.arena_len() * 4 <= 64 * 1024);
        assert_eq!(arch.features(), 128);
        // 7.7 MFLOP per glimpse, as the issue counts it.
        assert_eq!(2 * arch.macs(), 7_680_512);
    }

    #[test]
    fn crc_matches_zlib() {
        let mut crc = Crc32::new();
        crc.update(b"123456789");
        assert_eq!(crc.finish(), 0xCBF4_3926);
    }

    #[test]
    fn absurd_architectures_are_refused_without_overflow() {
        let mut arch = Architecture::PAPER;
        arch.filters = usize::MAX;
        assert!(arch.layout().is_err());
        arch = Architecture::PAPER;
        arch.image = 30;
        assert!(arch.validate().is_err());
        arch = Architecture::PAPER;
        arch.blocks = 0;
        assert!(arch.validate().is_err());
    }
}
