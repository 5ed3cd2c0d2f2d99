//! The native weights file (`perception.weights`): the exported perception step as one flat,
//! checksummed array of little-endian 32-bit words, laid out for the kernels, so a device can
//! run it straight from flash with nothing to parse but a header.
//!
//! | words | content |
//! |---|---|
//! | 0 | magic `MVWT` ([`WEIGHTS_MAGIC`]) |
//! | 1 | format version: 1, or [`WEIGHTS_VERSION`] (2) for a file of residual blocks |
//! | 2 | element type ([`Precision`]): 0 = f32, 1 = int8 dense layers, 2 = int8 convolutions and dense layers |
//! | 3..=9 | the [`Architecture`]: image side S, blocks B (bits 0..8 of word 4; bits 8..16 hold the [`BlockForm`], 0 in version 1), filters F, moves M, move embedding E, fusion U, hidden H |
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
//! - with [`BlockForm::Residual`], right after each block's bias, its second convolution
//!   `encoder.{i}.conv2.weight` in the Winograd domain `[16][F][F]` (C_in = F in every block),
//!   then `encoder.{i}.conv2.bias` `[F]`, its batch norm folded as the first's;
//! - `move_embedding.weight` `[M][E]` (one row per move: the one-hot input picks a row), then
//!   `move_embedding.bias` `[E]`;
//! - `fusion.weight` `[U][D]` with `D = F * (S / 2^B)^2 + E`: the columns take the pooled features
//!   channels-last, `(y, x, c)`, then the move embedding; `fusion.bias` `[U]`;
//! - `gru.input.weight` `[3H][U]`, `gru.input.bias` `[3H]`, `gru.hidden.weight` `[3H][H]`,
//!   `gru.hidden.bias` `[3H]` (gate rows r, z, n);
//! - `policy.weight` `[M][H]`, `policy.bias` `[M]`.
//!
//! **Element type 1, int8 dense layers** ([`Precision::Int8Dense`]): the same tensors in the same
//! order, but each dense weight (`fusion`, `gru.input`, `gru.hidden`, `policy`) is int8,
//! symmetric, one scale per output row (per output channel): its `rows * cols` bytes, row-major,
//! packed four to a word (the last word zero-padded), followed by the `[rows]` f32 scales
//! (`w ≈ scale[r] * q[r][c]`), then the f32 bias as before. The payload ends with three f32
//! activation scales, `activation.scale` (the fusion input, the GRU input, the state): the
//! engine quantises each dense layer's input to int16 with its scale (calibrated at export on
//! real views), multiplies in int32, and dequantises per row. Convolutions and the move
//! embedding stay f32: on CPUs without int8 dot products, the f32 Winograd blocks multiply no
//! slower than int8 would, while the dense layers are bound by the bytes of their weights.
//!
//! **Element type 2, int8 convolutions and dense layers** ([`Precision::Int8Conv`]), for CPUs
//! with int8 dot products (AArch64's `sdot`): as element type 1, but every block stores its
//! convolution as int8, symmetric, one scale per output channel, in the dot-product instructions'
//! operand order (packed four to a word), then the `[F]` f32 scales, then the f32 bias:
//! - block 0 (one input channel): `[3][F][4]`, 12 F bytes (kernel row `ky`, the output channel,
//!   `kx` 0..=2 and a fourth code that must be 0: each row's three taps are one group of four);
//! - every later block: the `9 C_in F` bytes as `[9][C_in / 4][F][4]` (tap `ky * 3 + kx`, a group
//!   of four input channels, the output channel, the channel within the group).
//!
//! The payload ends with the three dense activation scales, then one int8 activation scale per
//! block (its input, the view for block 0, calibrated at export; the codes are `x / scale`
//! rounded, at most 127 in magnitude). `F` must be a multiple of 4 where there is a block after
//! the first.

/// `MVWT`, little-endian.
pub const WEIGHTS_MAGIC: u32 = u32::from_le_bytes(*b"MVWT");
/// The newest weights format version, which this build reads and writes: version 2 adds the
/// [`BlockForm`] (word 4, bits 8..16). Files of plain blocks are still written as version 1 (the
/// form bits are 0), so that their bytes, and the readers of version 1, stay as they were.
pub const WEIGHTS_VERSION: u32 = 2;
/// The version of files whose blocks are all [`BlockForm::Conv`].
pub const WEIGHTS_VERSION_PLAIN: u32 = 1;

/// How each convolution block is made (word 4, bits 8..16, of a version 2 file).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockForm {
    /// conv3x3 pad 1 + bias + ReLU + max-pool 2x2 (the paper's Conv4).
    Conv,
    /// Two convolutions with a skip: `a = conv(x) + b`, `y = max-pool(ReLU(a + conv2(ReLU(a)) +
    /// b2))` (batch norms folded); the trainer's `model.form = "residual"`.
    Residual,
}

impl BlockForm {
    /// The header's code.
    pub const fn code(self) -> u32 {
        match self {
            BlockForm::Conv => 0,
            BlockForm::Residual => 1,
        }
    }

    /// The form of a code.
    pub const fn from_code(code: u32) -> Result<BlockForm, WeightsError> {
        match code {
            0 => Ok(BlockForm::Conv),
            1 => Ok(BlockForm::Residual),
            other => Err(WeightsError::Form(other)),
        }
    }

    /// Name for reports.
    pub const fn name(self) -> &'static str {
        match self {
            BlockForm::Conv => "conv",
            BlockForm::Residual => "residual",
        }
    }
}
/// Element type code of f32 payloads.
pub const DTYPE_F32: u32 = 0;
/// Element type code of int8 dense layers ([`Precision::Int8Dense`]).
pub const DTYPE_INT8_DENSE: u32 = 1;
/// Element type code of int8 convolutions and dense layers ([`Precision::Int8Conv`]).
pub const DTYPE_INT8_CONV: u32 = 2;
/// Activation scales at the end of an int8 payload (fusion input, GRU input, state).
pub const ACTIVATION_SCALES: usize = 3;

/// How a weights file stores its dense layers (the header's element type).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// Every tensor f32.
    F32,
    /// Dense weights int8 with per-row scales, int16 activations (see the module docs).
    Int8Dense,
    /// As [`Precision::Int8Dense`], and the convolutions after block 0 int8 with per-channel
    /// scales and int8 activations, for the dot-product kernels (see the module docs).
    Int8Conv,
}

impl Precision {
    /// The header's element type code.
    pub const fn code(self) -> u32 {
        match self {
            Precision::F32 => DTYPE_F32,
            Precision::Int8Dense => DTYPE_INT8_DENSE,
            Precision::Int8Conv => DTYPE_INT8_CONV,
        }
    }

    /// The precision of an element type code.
    pub const fn from_code(code: u32) -> Result<Precision, WeightsError> {
        match code {
            DTYPE_F32 => Ok(Precision::F32),
            DTYPE_INT8_DENSE => Ok(Precision::Int8Dense),
            DTYPE_INT8_CONV => Ok(Precision::Int8Conv),
            other => Err(WeightsError::Dtype(other)),
        }
    }

    /// Name for reports.
    pub const fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Int8Dense => "int8",
            Precision::Int8Conv => "int8-conv",
        }
    }

    /// Whether the dense layers are int8 (element types 1 and 2).
    pub const fn int8_dense(self) -> bool {
        matches!(self, Precision::Int8Dense | Precision::Int8Conv)
    }

    /// Whether the convolutions are int8 (element type 2, every block).
    pub const fn int8_conv(self) -> bool {
        matches!(self, Precision::Int8Conv)
    }
}
/// Words before the payload.
pub const HEADER_WORDS: usize = 11;
/// Bytes after the view's padded int8 codes that block 0's int8 kernel may read (the fourth,
/// zero-weighted tap of a kernel row at the last column): the scratch holds them.
pub const VIEW_CODE_SLACK: usize = 4;
/// Winograd F(2x2, 3x3) tiles transformed and multiplied together (the scratch is sized for
/// this many).
pub const WINOGRAD_TILES: usize = 4;
/// Most convolution blocks an architecture may have.
pub const MAX_BLOCKS: usize = 8;
/// Largest image side, filter count, width of a dense layer, or move count a file may claim.
pub const MAX_DIMENSION: usize = 4096;

/// The payload's tensors, in order (`encoder.{i}` repeats for every block, its `conv2` tensors in
/// residual files only).
pub const TENSOR_ORDER: [&str; 14] = [
    "encoder.{i}.conv.weight",
    "encoder.{i}.conv.bias",
    // Residual blocks only.
    "encoder.{i}.conv2.weight",
    "encoder.{i}.conv2.bias",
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
    #[error("weights format version {0} is not supported (this build reads versions 1 and {WEIGHTS_VERSION})")]
    Version(u32),
    /// A block form code this build does not implement.
    #[error("block form {0} is not supported (0 = conv, 1 = residual)")]
    Form(u32),
    #[error(
        "element type {0} is not supported (0 = f32, 1 = int8 dense layers, 2 = int8 convolutions and dense layers)"
    )]
    Dtype(u32),
    #[error("invalid architecture: {0}")]
    Architecture(&'static str),
    /// A size derived from the header (named) does not fit the device's 32-bit word.
    #[error("invalid architecture: its {0} overflows 32 bits")]
    Overflow(&'static str),
    /// A NaN or infinite value in an f32 tensor of the payload (index within the tensor).
    #[error("`{tensor}` value {index} is NaN or infinite")]
    NotFinite { tensor: TensorName, index: usize },
    /// An int8 dense layer's row scale that is NaN, infinite, 0 or negative.
    #[error("`{tensor}` row {row} has a scale that is not finite and above 0")]
    RowScale { tensor: TensorName, row: usize },
    #[error("the file has {found} words, its header implies {expected}")]
    Length { expected: usize, found: usize },
    #[error("the header declares a payload of {declared} words, its architecture implies {implied}")]
    Payload { declared: usize, implied: usize },
    #[error("checksum mismatch: stored {stored:#010x}, computed {computed:#010x} (corrupt file?)")]
    Checksum { stored: u32, computed: u32 },
    /// A nonzero code where block 0's int8 filters hold the fourth, unused tap of a kernel row.
    #[error("`{tensor}` code {index} is a kernel row's unused fourth tap and must be 0")]
    PadCode { tensor: TensorName, index: usize },
    #[error("the bytes are not 4-byte aligned, or their length is not a multiple of 4")]
    Misaligned,
    #[error("this target is big-endian: load the file word by word instead")]
    BigEndian,
}

/// A payload tensor, as errors name it (the dotted names of [`TENSOR_ORDER`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorName {
    /// `encoder.{i}.conv.weight`.
    ConvWeight(usize),
    /// `encoder.{i}.conv.bias`.
    ConvBias(usize),
    /// `encoder.{i}.conv2.weight` (a residual block's second convolution).
    Conv2Weight(usize),
    /// `encoder.{i}.conv2.bias`.
    Conv2Bias(usize),
    /// Any other tensor, by its dotted name (`fusion.weight`, `policy.bias`, ...).
    Named(&'static str),
}

impl core::fmt::Display for TensorName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            TensorName::ConvWeight(i) => write!(f, "encoder.{i}.conv.weight"),
            TensorName::ConvBias(i) => write!(f, "encoder.{i}.conv.bias"),
            TensorName::Conv2Weight(i) => write!(f, "encoder.{i}.conv2.weight"),
            TensorName::Conv2Bias(i) => write!(f, "encoder.{i}.conv2.bias"),
            TensorName::Named(name) => f.write_str(name),
        }
    }
}

/// The perception step's shape: Conv4-style encoder, move embedding, fusion, GRU, policy head.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Architecture {
    /// Side S of the square input view.
    pub image: usize,
    /// Convolution blocks B (conv3x3 pad 1 + bias + ReLU + max-pool 2x2, or as `form` says).
    pub blocks: usize,
    /// How every block is made.
    pub form: BlockForm,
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

/// Where each tensor starts in the file's words. For [`Precision::Int8Dense`], a dense weight's
/// offset is that of its packed bytes, and `*_scale` are its row scales (0 in f32 files).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub precision: Precision,
    pub conv_weight: [usize; MAX_BLOCKS],
    pub conv_bias: [usize; MAX_BLOCKS],
    /// Per-output-channel scales of the int8 convolutions ([`Precision::Int8Conv`]; 0
    /// otherwise).
    pub conv_scale: [usize; MAX_BLOCKS],
    /// A residual block's second convolution (Winograd domain) and bias (0 for plain blocks).
    pub conv2_weight: [usize; MAX_BLOCKS],
    pub conv2_bias: [usize; MAX_BLOCKS],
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
    pub fusion_scale: usize,
    pub gru_input_scale: usize,
    pub gru_hidden_scale: usize,
    pub policy_scale: usize,
    /// The [`ACTIVATION_SCALES`] activation scales (int8 files; 0 in f32 files), followed in
    /// [`Precision::Int8Conv`] files by one per block.
    pub activation_scales: usize,
    /// Payload words.
    pub payload: usize,
}

// The layout arithmetic is checked u32, the device's word: the header's fields are u32 words,
// and every size derived from them (features, buffers, arena, tensor and payload lengths,
// multiply-adds) must fit one too, whatever the target's usize. A header whose sizes do not is
// a [`WeightsError::Overflow`] at parse, so a crafted header cannot wrap them on a 32-bit device.
const _: () = assert!(usize::BITS >= 32, "the weights format needs a usize of at least 32 bits");

/// The value of an `Ok`, or an early return of the error: `?` for a `const fn`.
macro_rules! tri {
    ($e:expr) => {
        match $e {
            Ok(v) => v,
            Err(e) => return Err(e),
        }
    };
}

/// `a * b`, or [`WeightsError::Overflow`] naming `what`.
const fn mul32(a: u32, b: u32, what: &'static str) -> Result<u32, WeightsError> {
    match a.checked_mul(b) {
        Some(v) => Ok(v),
        None => Err(WeightsError::Overflow(what)),
    }
}

/// `a + b`, or [`WeightsError::Overflow`] naming `what`.
const fn add32(a: u32, b: u32, what: &'static str) -> Result<u32, WeightsError> {
    match a.checked_add(b) {
        Some(v) => Ok(v),
        None => Err(WeightsError::Overflow(what)),
    }
}

/// A field as the u32 word the header stores it in.
const fn word32(v: usize, what: &'static str) -> Result<u32, WeightsError> {
    if v > u32::MAX as usize {
        Err(WeightsError::Overflow(what))
    } else {
        Ok(v as u32)
    }
}

/// An [`Architecture`]'s fields as header words (blocks at most [`MAX_BLOCKS`]).
#[derive(Clone, Copy)]
struct Words {
    image: u32,
    blocks: u32,
    residual: bool,
    filters: u32,
    moves: u32,
    move_embedding: u32,
    fusion: u32,
    hidden: u32,
}

const FEATURES: &str = "feature count";
const BUFFER: &str = "activation buffer size";
const MACS: &str = "multiply-add count";
const PAYLOAD: &str = "payload size";

impl Architecture {
    /// The shipped model's: 32 x 32 views, four blocks of 32 filters, 25 moves, embedding 64,
    /// fusion 256, state 256.
    pub const PAPER: Architecture = Architecture {
        image: 32,
        blocks: 4,
        form: BlockForm::Conv,
        filters: 32,
        moves: 25,
        move_embedding: 64,
        fusion: 256,
        hidden: 256,
    };

    /// Checks every field against the format's limits: positive, at most [`MAX_DIMENSION`],
    /// `1..=MAX_BLOCKS` blocks, and S divisible by `2^B`; and every derived size (features,
    /// fusion input, buffers, arena, multiply-adds) against u32 ([`WeightsError::Overflow`]).
    /// [`Architecture::layout_for`] adds the tensor and payload sizes.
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
        self.checked_arena_len()?;
        self.checked_executed_macs()?;
        Ok(())
    }

    /// The fields as u32 words; more than [`MAX_BLOCKS`] blocks is refused (the loops over
    /// blocks stay short on any input).
    const fn words(&self) -> Result<Words, WeightsError> {
        if self.blocks > MAX_BLOCKS {
            return Err(WeightsError::Architecture("blocks must be in 1..=8"));
        }
        Ok(Words {
            image: tri!(word32(self.image, "image side")),
            blocks: self.blocks as u32,
            residual: matches!(self.form, BlockForm::Residual),
            filters: tri!(word32(self.filters, "filter count")),
            moves: tri!(word32(self.moves, "move count")),
            move_embedding: tri!(word32(self.move_embedding, "move embedding width")),
            fusion: tri!(word32(self.fusion, "fusion width")),
            hidden: tri!(word32(self.hidden, "state size")),
        })
    }

    /// Side of block `i`'s input (`S / 2^i`; 0 past the word's bits).
    pub const fn side(&self, block: usize) -> usize {
        if block >= usize::BITS as usize {
            0
        } else {
            self.image >> block
        }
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
    /// (Winograd domain, later blocks), in checked u32.
    pub fn conv_weight_len(&self, block: usize) -> Result<usize, WeightsError> {
        const WHAT: &str = "convolution filter size";
        let taps = if block == 0 { 9 } else { 16 };
        let (cin, f) = (word32(self.channels_in(block), WHAT)?, word32(self.filters, WHAT)?);
        Ok(mul32(mul32(taps, cin, WHAT)?, f, WHAT)? as usize)
    }

    /// Values of a residual block's second filter, `16 F F` (Winograd domain), in checked u32.
    pub fn conv2_weight_len(&self) -> Result<usize, WeightsError> {
        const WHAT: &str = "convolution filter size";
        let f = word32(self.filters, WHAT)?;
        Ok(mul32(mul32(16, f, WHAT)?, f, WHAT)? as usize)
    }

    /// Bytes of block `block`'s int8 filters in a [`Precision::Int8Conv`] file: `12 F` for block
    /// 0 (`[3][F][4]`), `9 C_in F` for the others (`[9][C_in / 4][F][4]`).
    pub fn int8_conv_weight_bytes(&self, block: usize) -> Result<usize, WeightsError> {
        const WHAT: &str = "convolution filter size";
        let (taps, cin, f) =
            (if block == 0 { 12 } else { 9 }, word32(self.channels_in(block), WHAT)?, word32(self.filters, WHAT)?);
        Ok(mul32(mul32(taps, cin, WHAT)?, f, WHAT)? as usize)
    }

    /// [`Architecture::features`] in checked u32.
    pub const fn checked_features(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        let side = a.image >> a.blocks;
        mul32(tri!(mul32(a.filters, side, FEATURES)), side, FEATURES)
    }

    /// [`Architecture::fusion_input`] in checked u32.
    pub const fn checked_fusion_input(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        add32(tri!(self.checked_features()), a.move_embedding, "fusion input width")
    }

    /// [`Architecture::buffers`] in checked u32.
    pub const fn checked_buffers(&self) -> Result<[u32; 3], WeightsError> {
        self.checked_buffers_for(Precision::F32)
    }

    /// [`Architecture::buffers_for`] in checked u32.
    pub const fn checked_buffers_for(&self, precision: Precision) -> Result<[u32; 3], WeightsError> {
        let a = tri!(self.words());
        let mut len = [0u32; 3];
        let padded = tri!(add32(a.image, 2, BUFFER));
        len[0] = tri!(mul32(padded, padded, BUFFER));
        let mut i = 0;
        while i < a.blocks {
            let out = a.image >> (i + 1);
            let size = if i + 1 == a.blocks {
                tri!(self.checked_fusion_input())
            } else {
                tri!(mul32(tri!(mul32(out, out, BUFFER)), a.filters, BUFFER))
            };
            let b = ((i + 1) % 2) as usize;
            if size > len[b] {
                len[b] = size;
            }
            i += 1;
        }
        let dense = tri!(add32(a.fusion, tri!(mul32(7, a.hidden, BUFFER)), BUFFER));
        let b = ((a.blocks + 1) % 2) as usize;
        if dense > len[b] {
            len[b] = dense;
        }
        if a.blocks > 1 || a.residual {
            len[2] = tri!(mul32(16 * WINOGRAD_TILES as u32 * 2, a.filters, BUFFER));
            if matches!(precision, Precision::Int8Conv) {
                // Or block 1's input (the largest after the view) as zero-padded int8 codes,
                // four a word.
                let padded = tri!(add32(a.image >> 1, 2, BUFFER));
                let codes = tri!(mul32(tri!(mul32(padded, padded, BUFFER)), a.filters, BUFFER)).div_ceil(4);
                if codes > len[2] {
                    len[2] = codes;
                }
            }
        }
        if matches!(precision, Precision::Int8Conv) {
            // Or the view as zero-padded int8 codes, and the 4 bytes past them that block 0's
            // kernel reads (times a zero code).
            let padded = tri!(add32(a.image, 2, BUFFER));
            let codes = tri!(add32(tri!(mul32(padded, padded, BUFFER)), VIEW_CODE_SLACK as u32, BUFFER)).div_ceil(4);
            if codes > len[2] {
                len[2] = codes;
            }
        }
        if a.residual {
            // And, before the Winograd scratch, a block's unpooled first convolution `a` (the
            // second's input and the skip), block 0's the largest.
            len[2] = tri!(add32(len[2], tri!(self.checked_skip_len()), BUFFER));
        }
        Ok(len)
    }

    /// Values of the skip region of a residual architecture's scratch (block 0's unpooled
    /// `[S][S][F]`; 0 for plain blocks), in checked u32.
    pub const fn checked_skip_len(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        if !a.residual {
            return Ok(0);
        }
        mul32(tri!(mul32(a.image, a.image, BUFFER)), a.filters, BUFFER)
    }

    /// [`Architecture::arena_len`] in checked u32.
    pub const fn checked_arena_len(&self) -> Result<u32, WeightsError> {
        self.checked_arena_len_for(Precision::F32)
    }

    /// [`Architecture::arena_len_for`] in checked u32.
    pub const fn checked_arena_len_for(&self, precision: Precision) -> Result<u32, WeightsError> {
        const WHAT: &str = "arena length";
        let b = tri!(self.checked_buffers_for(precision));
        add32(tri!(add32(b[0], b[1], WHAT)), b[2], WHAT)
    }

    /// [`Architecture::macs`] in checked u32.
    pub const fn checked_macs(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        let mut total = 0u32;
        let mut i = 0;
        while i < a.blocks {
            let s = a.image >> i;
            let cin = if i == 0 { 1 } else { a.filters };
            let block = tri!(mul32(tri!(mul32(tri!(mul32(s, s, MACS)), 9, MACS)), cin, MACS));
            total = tri!(add32(total, tri!(mul32(block, a.filters, MACS)), MACS));
            if a.residual {
                let second = tri!(mul32(tri!(mul32(tri!(mul32(s, s, MACS)), 9, MACS)), a.filters, MACS));
                total = tri!(add32(total, tri!(mul32(second, a.filters, MACS)), MACS));
            }
            i += 1;
        }
        add32(total, tri!(self.checked_dense_macs()), MACS)
    }

    /// [`Architecture::dense_macs`] in checked u32.
    pub const fn checked_dense_macs(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        let fusion = tri!(mul32(a.fusion, tri!(self.checked_fusion_input()), MACS));
        let gates = tri!(mul32(tri!(mul32(3, a.hidden, MACS)), tri!(add32(a.fusion, a.hidden, MACS)), MACS));
        let policy = tri!(mul32(a.moves, a.hidden, MACS));
        add32(tri!(add32(fusion, gates, MACS)), policy, MACS)
    }

    /// [`Architecture::executed_macs`] in checked u32.
    pub const fn checked_executed_macs(&self) -> Result<u32, WeightsError> {
        let a = tri!(self.words());
        let macs = tri!(self.checked_macs());
        let mut saved = 0u32;
        let mut i = 0;
        while i < a.blocks {
            let s = a.image >> i;
            // `s^2 C_in F (36 - 16) / 4`, as `5 s^2 C_in F`: the same count, and no larger than
            // the block's `9 s^2 C_in F` already counted in `macs`. Every convolution from F
            // channels runs by Winograd: every block's but block 0's first.
            let block = tri!(mul32(tri!(mul32(tri!(mul32(s, s, MACS)), a.filters, MACS)), a.filters, MACS));
            let winograd = (i > 0) as u32 + a.residual as u32;
            saved = tri!(add32(saved, tri!(mul32(block, 5 * winograd, MACS)), MACS));
            i += 1;
        }
        match macs.checked_sub(saved) {
            Some(v) => Ok(v),
            None => Err(WeightsError::Overflow(MACS)),
        }
    }

    /// Pooled feature values after the last block (`F * (S / 2^B)^2`).
    ///
    /// # Panics
    /// On an architecture [`Architecture::validate`] refuses for a size that overflows u32
    /// (never on a parsed file's; [`Architecture::checked_features`] returns the error).
    pub const fn features(&self) -> usize {
        match self.checked_features() {
            Ok(v) => v as usize,
            Err(_) => panic!("the feature count overflows u32: validate the architecture first"),
        }
    }

    /// The fusion layer's input width D (features, then the move embedding). Panics as
    /// [`Architecture::features`] does ([`Architecture::checked_fusion_input`] does not).
    pub const fn fusion_input(&self) -> usize {
        match self.checked_fusion_input() {
            Ok(v) => v as usize,
            Err(_) => panic!("the fusion input width overflows u32: validate the architecture first"),
        }
    }

    /// Tensor offsets (from the start of the file) and the payload size of an f32 file, with
    /// checked arithmetic.
    pub fn layout(&self) -> Result<Layout, WeightsError> {
        self.layout_for(Precision::F32)
    }

    /// [`Architecture::layout`] for a file of `precision`: [`Architecture::validate`], then every
    /// tensor's length, offset, the payload and the file in checked u32.
    pub fn layout_for(&self, precision: Precision) -> Result<Layout, WeightsError> {
        self.validate()?;
        let int8 = precision.int8_dense();
        if int8 && self.form != BlockForm::Conv {
            return Err(WeightsError::Architecture("int8 files have plain blocks only"));
        }
        if precision == Precision::Int8Conv && self.blocks > 1 && self.filters % 4 != 0 {
            return Err(WeightsError::Architecture("int8 convolutions need a multiple of 4 filters"));
        }
        self.checked_arena_len_for(precision)?;
        let a = self.words()?;
        let mut at = HEADER_WORDS as u32;
        let mut take = |n: u32| -> Result<usize, WeightsError> {
            let start = at;
            at = add32(at, n, PAYLOAD)?;
            Ok(start as usize)
        };
        let mut conv_weight = [0; MAX_BLOCKS];
        let mut conv_bias = [0; MAX_BLOCKS];
        let mut conv_scale = [0; MAX_BLOCKS];
        let mut conv2_weight = [0; MAX_BLOCKS];
        let mut conv2_bias = [0; MAX_BLOCKS];
        for i in 0..self.blocks {
            if precision.int8_conv() {
                conv_weight[i] = take((self.int8_conv_weight_bytes(i)? as u32).div_ceil(4))?;
                conv_scale[i] = take(a.filters)?;
            } else {
                conv_weight[i] = take(self.conv_weight_len(i)? as u32)?;
            }
            conv_bias[i] = take(a.filters)?;
            if a.residual {
                conv2_weight[i] = take(self.conv2_weight_len()? as u32)?;
                conv2_bias[i] = take(a.filters)?;
            }
        }
        let embedding_weight = take(mul32(a.moves, a.move_embedding, "`move_embedding.weight` size")?)?;
        let embedding_bias = take(a.move_embedding)?;
        // A dense layer: weight, then (int8) row scales, then bias.
        let mut dense = |rows: u32, cols: u32, what: &'static str| -> Result<[usize; 3], WeightsError> {
            let values = mul32(rows, cols, what)?;
            let weight = take(if int8 { values.div_ceil(4) } else { values })?;
            let scale = if int8 { take(rows)? } else { 0 };
            Ok([weight, scale, take(rows)?])
        };
        let gates = mul32(3, a.hidden, "GRU gate count")?;
        let [fusion_weight, fusion_scale, fusion_bias] =
            dense(a.fusion, self.checked_fusion_input()?, "`fusion.weight` size")?;
        let [gru_input_weight, gru_input_scale, gru_input_bias] = dense(gates, a.fusion, "`gru.input.weight` size")?;
        let [gru_hidden_weight, gru_hidden_scale, gru_hidden_bias] =
            dense(gates, a.hidden, "`gru.hidden.weight` size")?;
        let [policy_weight, policy_scale, policy_bias] = dense(a.moves, a.hidden, "`policy.weight` size")?;
        let activation_scales = if int8 { take(self.activation_scale_count(precision) as u32)? } else { 0 };
        let end = take(0)? as u32;
        // The checksum word after the payload must be addressable too.
        add32(end, 1, "file size")?;
        let payload = (end - HEADER_WORDS as u32) as usize;
        Ok(Layout {
            precision,
            conv_weight,
            conv_bias,
            conv_scale,
            conv2_weight,
            conv2_bias,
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
            fusion_scale,
            gru_input_scale,
            gru_hidden_scale,
            policy_scale,
            activation_scales,
            payload,
        })
    }

    /// Activation scales at the end of a `precision` payload: none in f32, the
    /// [`ACTIVATION_SCALES`] of the dense layers in int8, and one more per block (its input)
    /// with int8 convolutions.
    pub const fn activation_scale_count(&self, precision: Precision) -> usize {
        match precision {
            Precision::F32 => 0,
            Precision::Int8Dense => ACTIVATION_SCALES,
            Precision::Int8Conv => ACTIVATION_SCALES + self.blocks,
        }
    }

    /// Words of the whole f32 file: header, payload, checksum.
    pub fn file_words(&self) -> Result<usize, WeightsError> {
        self.file_words_for(Precision::F32)
    }

    /// Words of the whole file of `precision` (at most `u32::MAX`: [`Architecture::layout_for`]
    /// checks it).
    pub fn file_words_for(&self, precision: Precision) -> Result<usize, WeightsError> {
        Ok(HEADER_WORDS + self.layout_for(precision)?.payload + 1)
    }

    /// The activation arena's three regions (f32 values): two ping-pong buffers and the
    /// Winograd scratch. Block `i` reads buffer `i % 2` and writes its pooled output into the
    /// other, channels-last (block 0's input, the view, zero-padded by one pixel for the direct
    /// kernel; the Winograd blocks treat the border as zero themselves); the last block writes
    /// the features, followed by the move embedding; the dense layers (fusion, both GRU
    /// projections, the new state) then use the other buffer. The scratch holds the transformed
    /// inputs and products of [`WINOGRAD_TILES`] tiles. Panics as [`Architecture::features`]
    /// does ([`Architecture::checked_buffers`] does not).
    pub const fn buffers(&self) -> [usize; 3] {
        self.buffers_for(Precision::F32)
    }

    /// [`Architecture::buffers`] for a file of `precision`: for [`Precision::Int8Conv`], the
    /// scratch also holds a block's input as zero-padded int8 codes (block 1's, the largest
    /// after the view, and the view's with [`VIEW_CODE_SLACK`] bytes), where that is larger than
    /// the Winograd scratch (views above 32 px at 32 filters).
    pub const fn buffers_for(&self, precision: Precision) -> [usize; 3] {
        match self.checked_buffers_for(precision) {
            Ok([a, b, c]) => [a as usize, b as usize, c as usize],
            Err(_) => panic!("an activation buffer size overflows u32: validate the architecture first"),
        }
    }

    /// The activation arena the engine needs, in f32 values ([`Architecture::buffers`] summed),
    /// a `const fn` to size a `static` arena (where a bad architecture fails the build).
    ///
    /// # Panics
    /// On an architecture whose arena length overflows u32, which [`Architecture::validate`]
    /// refuses (so never on a parsed file's); [`Architecture::checked_arena_len`] returns the
    /// error instead.
    pub const fn arena_len(&self) -> usize {
        self.arena_len_for(Precision::F32)
    }

    /// [`Architecture::arena_len`] for a file of `precision` ([`Architecture::buffers_for`]).
    pub const fn arena_len_for(&self, precision: Precision) -> usize {
        match self.checked_arena_len_for(precision) {
            Ok(v) => v as usize,
            Err(_) => panic!("the arena length overflows u32: validate the architecture first"),
        }
    }

    /// Multiply-adds of the dense layers (fusion, the GRU's two gate products, policy) of one
    /// glimpse, which is also their weight count: each weight is read once a glimpse, so this
    /// is what they stream (4 bytes a weight in f32, 1 in int8). Panics as
    /// [`Architecture::features`] does ([`Architecture::checked_dense_macs`] does not).
    pub const fn dense_macs(&self) -> usize {
        match self.checked_dense_macs() {
            Ok(v) => v as usize,
            Err(_) => panic!("the multiply-add count overflows u32: validate the architecture first"),
        }
    }

    /// Multiply-adds of one glimpse as direct convolution and matrix-vector products: the
    /// count the benchmark's arithmetic floor is taken for. Panics as [`Architecture::features`]
    /// does ([`Architecture::checked_macs`] does not).
    pub const fn macs(&self) -> usize {
        match self.checked_macs() {
            Ok(v) => v as usize,
            Err(_) => panic!("the multiply-add count overflows u32: validate the architecture first"),
        }
    }

    /// Multiply-adds the engine executes: the Winograd blocks multiply 16 values per 2x2 outputs
    /// where direct convolution multiplies 36 (the transforms' additions not counted). Panics as
    /// [`Architecture::features`] does ([`Architecture::checked_executed_macs`] does not).
    pub const fn executed_macs(&self) -> usize {
        match self.checked_executed_macs() {
            Ok(v) => v as usize,
            Err(_) => panic!("the multiply-add count overflows u32: validate the architecture first"),
        }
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

/// The 3x3 filter whose Winograd transform is `u` ([`winograd_filter`] inverted): `g = L U Lᵀ`
/// with `L = [[1, 0, 0, 0], [0, 1, -1, 0], [0, 0, 0, 1]]`, a left inverse of `G` (`L G = I`), in
/// f64 and rounded once.
pub fn winograd_filter_inverse(u: &[f32; 16]) -> [f32; 9] {
    const L: [[f64; 4]; 3] = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let mut lu = [[0f64; 4]; 3];
    for (r, row) in L.iter().enumerate() {
        for c in 0..4 {
            lu[r][c] = (0..4).map(|k| row[k] * u[k * 4 + c] as f64).sum();
        }
    }
    let mut g = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            g[r * 3 + c] = (0..4).map(|k| lu[r][k] * L[c][k]).sum::<f64>() as f32;
        }
    }
    g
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
/// architecture and layout, every size derived from the header checked to fit u32 (before the
/// length, checksum and value checks of [`super::NativeModel::new`]).
pub fn read_header(words: &[f32]) -> Result<(Architecture, Layout), WeightsError> {
    if words.len() < HEADER_WORDS + 1 {
        return Err(WeightsError::TooShort(words.len()));
    }
    let word = |i: usize| words[i].to_bits();
    if word(0) != WEIGHTS_MAGIC {
        return Err(WeightsError::Magic);
    }
    let version = word(1);
    if version != WEIGHTS_VERSION_PLAIN && version != WEIGHTS_VERSION {
        return Err(WeightsError::Version(version));
    }
    let precision = Precision::from_code(word(2))?;
    let dim = |i: usize| word(i) as usize;
    // Version 1 has no form bits: its word 4 is the block count alone.
    // Version 1 has no form bits: its word 4 is the block count alone. Version 2 is for the
    // forms beyond plain blocks, so that a plain file has one encoding.
    let (blocks, form) = if version == WEIGHTS_VERSION_PLAIN {
        (dim(4), BlockForm::Conv)
    } else {
        match BlockForm::from_code(word(4) >> 8)? {
            BlockForm::Conv => return Err(WeightsError::Architecture("plain blocks are written as version 1")),
            form => ((word(4) & 0xFF) as usize, form),
        }
    };
    let arch = Architecture {
        image: dim(3),
        blocks,
        form,
        filters: dim(5),
        moves: dim(6),
        move_embedding: dim(7),
        fusion: dim(8),
        hidden: dim(9),
    };
    let layout = arch.layout_for(precision)?;
    if dim(10) != layout.payload {
        return Err(WeightsError::Payload { declared: dim(10), implied: layout.payload });
    }
    Ok((arch, layout))
}

/// The header words of an f32 file for `arch` (the writer's half of [`read_header`]).
pub fn header_words(arch: &Architecture) -> Result<[u32; HEADER_WORDS], WeightsError> {
    header_words_for(arch, Precision::F32)
}

/// The header words of a file of `precision` for `arch`.
pub fn header_words_for(arch: &Architecture, precision: Precision) -> Result<[u32; HEADER_WORDS], WeightsError> {
    let layout = arch.layout_for(precision)?;
    let as_word = |d: usize| d as u32;
    let (version, blocks) = match arch.form {
        BlockForm::Conv => (WEIGHTS_VERSION_PLAIN, as_word(arch.blocks)),
        form => (WEIGHTS_VERSION, as_word(arch.blocks) | form.code() << 8),
    };
    Ok([
        WEIGHTS_MAGIC,
        version,
        precision.code(),
        as_word(arch.image),
        blocks,
        as_word(arch.filters),
        as_word(arch.moves),
        as_word(arch.move_embedding),
        as_word(arch.fusion),
        as_word(arch.hidden),
        as_word(layout.payload),
    ])
}

/// Refuses activation scales that are not finite and above 0.
pub fn check_activation_scales(scales: &[f32]) -> Result<(), WeightsError> {
    if scales.iter().all(|s| s.is_finite() && *s > 0.0) {
        Ok(())
    } else {
        Err(WeightsError::Architecture("activation scales must be finite and above 0"))
    }
}

/// Refuses a payload holding a NaN or infinite f32 value ([`WeightsError::NotFinite`]: every
/// weight and bias of an f32 file; in an int8 file, the convolutions, the move embedding and the
/// dense biases) or an int8 row scale that is not finite and above 0 ([`WeightsError::RowScale`]),
/// naming the tensor and the value or row. The int8 codes are bytes, not f32, and need no check.
/// `words` is the whole file and `layout` its header's ([`read_header`]); a file shorter than
/// the layout is a [`WeightsError::Length`].
pub fn check_values(words: &[f32], arch: &Architecture, layout: &Layout) -> Result<(), WeightsError> {
    let values = |start: usize, len: usize| -> Result<&[f32], WeightsError> {
        let expected = start.checked_add(len).ok_or(WeightsError::Overflow(PAYLOAD))?;
        words.get(start..expected).ok_or(WeightsError::Length { expected, found: words.len() })
    };
    let finite = |tensor: TensorName, start: usize, len: usize| -> Result<(), WeightsError> {
        match values(start, len)?.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(WeightsError::NotFinite { tensor, index }),
            None => Ok(()),
        }
    };
    let a = arch.words()?;
    for i in 0..a.blocks as usize {
        if layout.precision.int8_conv() {
            let scales = values(layout.conv_scale[i], a.filters as usize)?;
            if let Some(row) = scales.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(WeightsError::RowScale { tensor: TensorName::ConvWeight(i), row });
            }
            if i == 0 {
                // Block 0's `[3][F][4]` codes: the fourth of each group multiplies the code past
                // a kernel row, so it must be 0.
                let bytes = arch.int8_conv_weight_bytes(0)?;
                for (w, &word) in values(layout.conv_weight[0], bytes / 4)?.iter().enumerate() {
                    if word.to_bits() >> 24 != 0 {
                        return Err(WeightsError::PadCode { tensor: TensorName::ConvWeight(0), index: 4 * w + 3 });
                    }
                }
            }
        } else {
            finite(TensorName::ConvWeight(i), layout.conv_weight[i], arch.conv_weight_len(i)?)?;
        }
        finite(TensorName::ConvBias(i), layout.conv_bias[i], a.filters as usize)?;
        if a.residual {
            finite(TensorName::Conv2Weight(i), layout.conv2_weight[i], arch.conv2_weight_len()?)?;
            finite(TensorName::Conv2Bias(i), layout.conv2_bias[i], a.filters as usize)?;
        }
    }
    let embedding = mul32(a.moves, a.move_embedding, PAYLOAD)?;
    finite(TensorName::Named("move_embedding.weight"), layout.embedding_weight, embedding as usize)?;
    finite(TensorName::Named("move_embedding.bias"), layout.embedding_bias, a.move_embedding as usize)?;
    let gates = mul32(3, a.hidden, PAYLOAD)?;
    let l = layout;
    let layers = [
        (
            "fusion.weight",
            "fusion.bias",
            [l.fusion_weight, l.fusion_scale, l.fusion_bias],
            a.fusion,
            arch.checked_fusion_input()?,
        ),
        (
            "gru.input.weight",
            "gru.input.bias",
            [l.gru_input_weight, l.gru_input_scale, l.gru_input_bias],
            gates,
            a.fusion,
        ),
        (
            "gru.hidden.weight",
            "gru.hidden.bias",
            [l.gru_hidden_weight, l.gru_hidden_scale, l.gru_hidden_bias],
            gates,
            a.hidden,
        ),
        ("policy.weight", "policy.bias", [l.policy_weight, l.policy_scale, l.policy_bias], a.moves, a.hidden),
    ];
    for (weight, bias, [w, scale, b], rows, cols) in layers {
        let tensor = TensorName::Named(weight);
        match layout.precision {
            Precision::F32 => finite(tensor, w, mul32(rows, cols, PAYLOAD)? as usize)?,
            Precision::Int8Dense | Precision::Int8Conv => {
                if let Some(row) = values(scale, rows as usize)?.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
                    return Err(WeightsError::RowScale { tensor, row });
                }
            }
        }
        finite(TensorName::Named(bias), b, rows as usize)?;
    }
    Ok(())
}

/// Largest int8 weight code (symmetric: -127..=127).
pub const INT8_MAX_CODE: f32 = 127.0;

/// Writes into `out` the [`Precision::Int8Dense`] form of the f32 weights file `file` (whole:
/// header, payload, checksum; checked as [`super::NativeModel::new`] checks it), with the given
/// activation scales (fusion input, GRU input, state; finite, above 0). `out` must hold exactly
/// [`Architecture::file_words_for`] words. Each dense row's scale is its largest `|w|` / 127
/// (1 for an all-zero row), its codes `w / scale` rounded half away from zero. No allocation.
pub fn quantize_file(
    file: &[f32],
    activation_scales: [f32; ACTIVATION_SCALES],
    out: &mut [f32],
) -> Result<(), WeightsError> {
    quantize_file_as(file, Precision::Int8Dense, &activation_scales, out)
}

/// `code` (int8) into byte `at` of the words from `start` on (little-endian, as the engine reads
/// them); the word must have been zeroed.
fn put_code(out: &mut [f32], start: usize, at: usize, code: i8) {
    let word = &mut out[start + at / 4];
    *word = f32::from_bits(word.to_bits() | ((code as u8 as u32) << (8 * (at % 4))));
}

/// `w / scale` rounded half away from zero to an int8 weight code.
fn weight_code(w: f32, scale: f32) -> i8 {
    let v = (w / scale).clamp(-INT8_MAX_CODE, INT8_MAX_CODE);
    (if v >= 0.0 { v + 0.5 } else { v - 0.5 }) as i8
}

/// As [`quantize_file`], into a file of `precision` (an int8 one): for
/// [`Precision::Int8Conv`], `activation_scales` also holds one scale per block
/// ([`Architecture::activation_scale_count`] in all), and each block's filters (the later ones
/// taken back from the Winograd domain, [`winograd_filter_inverse`]) become int8 codes with one
/// scale per output channel (its largest `|w|` / 127, 1 for an all-zero channel). No
/// allocation.
pub fn quantize_file_as(
    file: &[f32],
    precision: Precision,
    activation_scales: &[f32],
    out: &mut [f32],
) -> Result<(), WeightsError> {
    let model = super::NativeModel::new(file)?;
    if model.precision() != Precision::F32 || !precision.int8_dense() {
        return Err(WeightsError::Dtype(model.precision().code()));
    }
    let (arch, from) = (model.arch, model.layout);
    let to = arch.layout_for(precision)?;
    let count = arch.activation_scale_count(precision);
    if activation_scales.len() != count {
        return Err(WeightsError::Architecture("the activation scales do not match the file's blocks"));
    }
    check_activation_scales(activation_scales)?;
    let words = HEADER_WORDS + to.payload + 1;
    if out.len() != words {
        return Err(WeightsError::Length { expected: words, found: out.len() });
    }
    for (o, w) in out.iter_mut().zip(header_words_for(&arch, precision)?) {
        *o = f32::from_bits(w);
    }
    let f = arch.filters;
    for i in 0..arch.blocks {
        out[to.conv_bias[i]..to.conv_bias[i] + f].copy_from_slice(&file[from.conv_bias[i]..from.conv_bias[i] + f]);
        let len = arch.conv_weight_len(i)?;
        if !precision.int8_conv() {
            out[to.conv_weight[i]..to.conv_weight[i] + len].copy_from_slice(&file[from.conv_weight[i]..][..len]);
            continue;
        }
        let (cin, groups, u) = (arch.channels_in(i), arch.channels_in(i) / 4, &file[from.conv_weight[i]..][..len]);
        out[to.conv_weight[i]..to.conv_weight[i] + arch.int8_conv_weight_bytes(i)?.div_ceil(4)].fill(0.0);
        let channel_scale = |largest: f32| if largest > 0.0 { largest / INT8_MAX_CODE } else { 1.0 };
        if i == 0 {
            // `[3][3][1][F]` f32 into `[3][F][4]` codes, the fourth of each group 0.
            for o in 0..f {
                let scale = channel_scale((0..9).fold(0f32, |a, t| a.max(u[t * f + o].abs())));
                for t in 0..9 {
                    put_code(out, to.conv_weight[0], ((t / 3) * f + o) * 4 + t % 3, weight_code(u[t * f + o], scale));
                }
                out[to.conv_scale[0] + o] = scale;
            }
            continue;
        }
        // Filter (c, o) of the `[16][cin][F]` Winograd-domain tensor, in the spatial domain.
        let spatial = |c: usize, o: usize| {
            let mut t = [0f32; 16];
            for (p, v) in t.iter_mut().enumerate() {
                *v = u[(p * cin + c) * f + o];
            }
            winograd_filter_inverse(&t)
        };
        for o in 0..f {
            let scale = channel_scale((0..cin).flat_map(|c| spatial(c, o)).fold(0f32, |a, w| a.max(w.abs())));
            for c in 0..cin {
                for (t, &w) in spatial(c, o).iter().enumerate() {
                    put_code(out, to.conv_weight[i], ((t * groups + c / 4) * f + o) * 4 + c % 4, weight_code(w, scale));
                }
            }
            out[to.conv_scale[i] + o] = scale;
        }
    }
    // The move embedding (weight, then bias, adjacent in both).
    let embedding = from.fusion_weight - from.embedding_weight;
    out[to.embedding_weight..to.embedding_weight + embedding]
        .copy_from_slice(&file[from.embedding_weight..from.fusion_weight]);
    let (h, u, m) = (arch.hidden, arch.fusion, arch.moves);
    let layers = [
        (
            u,
            arch.fusion_input(),
            from.fusion_weight,
            from.fusion_bias,
            to.fusion_weight,
            to.fusion_scale,
            to.fusion_bias,
        ),
        (
            3 * h,
            u,
            from.gru_input_weight,
            from.gru_input_bias,
            to.gru_input_weight,
            to.gru_input_scale,
            to.gru_input_bias,
        ),
        (
            3 * h,
            h,
            from.gru_hidden_weight,
            from.gru_hidden_bias,
            to.gru_hidden_weight,
            to.gru_hidden_scale,
            to.gru_hidden_bias,
        ),
        (m, h, from.policy_weight, from.policy_bias, to.policy_weight, to.policy_scale, to.policy_bias),
    ];
    for (rows, cols, weight, bias, q_weight, q_scale, q_bias) in layers {
        out[q_weight..q_weight + (rows * cols).div_ceil(4)].fill(0.0);
        for r in 0..rows {
            let row = &file[weight + r * cols..][..cols];
            let largest = row.iter().fold(0f32, |a, w| a.max(w.abs()));
            let scale = if largest > 0.0 { largest / INT8_MAX_CODE } else { 1.0 };
            for (c, &w) in row.iter().enumerate() {
                put_code(out, q_weight, r * cols + c, weight_code(w, scale));
            }
            out[q_scale + r] = scale;
        }
        out[q_bias..q_bias + rows].copy_from_slice(&file[bias..bias + rows]);
    }
    out[to.activation_scales..to.activation_scales + count].copy_from_slice(activation_scales);
    out[words - 1] = f32::from_bits(crc32_words(&out[..words - 1]));
    Ok(())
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
        assert!(arch.checked_arena_len().is_err() && arch.checked_macs().is_err(), "errors, not panics");
        arch = Architecture::PAPER;
        arch.image = 30;
        assert!(arch.validate().is_err());
        arch = Architecture::PAPER;
        arch.blocks = 0;
        assert!(arch.validate().is_err());
        arch.blocks = usize::MAX;
        assert_eq!(arch.checked_buffers(), Err(WeightsError::Architecture("blocks must be in 1..=8")), "no long loop");
        assert_eq!(arch.side(usize::MAX), 0);
    }

    /// The header words of `arch`, its payload word `payload`, and one more word.
    fn crafted_header(arch: &Architecture, payload: u32) -> [f32; HEADER_WORDS + 1] {
        let fields = [arch.image, arch.blocks, arch.filters, arch.moves, arch.move_embedding, arch.fusion, arch.hidden];
        let mut words = [0f32; HEADER_WORDS + 1];
        words[0] = f32::from_bits(WEIGHTS_MAGIC);
        words[1] = f32::from_bits(WEIGHTS_VERSION_PLAIN);
        words[2] = f32::from_bits(DTYPE_F32);
        for (w, f) in words[3..10].iter_mut().zip(fields) {
            *w = f32::from_bits(f as u32);
        }
        words[10] = f32::from_bits(payload);
        words
    }

    #[test]
    fn headers_whose_sizes_overflow_32_bits_are_refused_at_parse() {
        // Every field within the format's limits, but derived sizes past u32 (each of these
        // wrapped on a 32-bit device before the arithmetic was checked).
        let features = Architecture { image: 4096, blocks: 1, filters: 4096, ..Architecture::PAPER };
        assert_eq!(features.checked_features(), Err(WeightsError::Overflow("feature count")));
        assert_eq!(read_header(&crafted_header(&features, 0)), Err(WeightsError::Overflow("feature count")));
        let e = std::format!("{}", WeightsError::Overflow("feature count"));
        assert_eq!(e, "invalid architecture: its feature count overflows 32 bits");
        // 2048^2 * 4096 values in the first block's output buffer.
        let buffer = Architecture { image: 4096, blocks: 8, filters: 4096, ..Architecture::PAPER };
        assert_eq!(buffer.checked_features(), Ok(4096 * 16 * 16), "the features alone fit");
        assert_eq!(buffer.checked_arena_len(), Err(WeightsError::Overflow("activation buffer size")));
        assert_eq!(read_header(&crafted_header(&buffer, 0)), Err(WeightsError::Overflow("activation buffer size")));
        // An arena that fits, but 9 * 2^34 multiply-adds in the second block.
        let macs = Architecture { image: 64, blocks: 2, filters: 4096, ..Architecture::PAPER };
        assert!(macs.checked_arena_len().is_ok());
        assert_eq!(macs.checked_macs(), Err(WeightsError::Overflow("multiply-add count")));
        assert_eq!(read_header(&crafted_header(&macs, 0)), Err(WeightsError::Overflow("multiply-add count")));
        let mut file = crafted_header(&macs, 0).to_vec();
        file.push(0.0);
        assert!(matches!(super::super::NativeModel::new(file.as_slice()), Err(WeightsError::Overflow(_))));
        // The checked and the const forms agree where both answer, and the const form sizes a
        // static arena at compile time.
        const ARENA: usize = Architecture::PAPER.arena_len();
        let paper = Architecture::PAPER;
        assert_eq!(paper.checked_arena_len(), Ok(ARENA as u32));
        assert_eq!(paper.checked_buffers().map(|b| b.map(|v| v as usize)), Ok(paper.buffers()));
        assert_eq!(paper.checked_features().map(|v| v as usize), Ok(paper.features()));
        assert_eq!(paper.checked_fusion_input().map(|v| v as usize), Ok(paper.fusion_input()));
        assert_eq!(paper.checked_macs().map(|v| v as usize), Ok(paper.macs()));
        assert_eq!(paper.checked_executed_macs().map(|v| v as usize), Ok(paper.executed_macs()));
        assert_eq!(paper.executed_macs(), 2_119_936);
        // The dense layers' weights (fusion 192 x 256, the GRU's 768 x 256 twice, policy 25 x 256).
        assert_eq!(paper.checked_dense_macs().map(|v| v as usize), Ok(paper.dense_macs()));
        assert_eq!(paper.dense_macs(), 192 * 256 + 2 * 768 * 256 + 25 * 256);
        assert!(paper.dense_macs() < paper.executed_macs());
        let (_, layout) = read_header(&crafted_header(&paper, paper.layout().unwrap().payload as u32)).unwrap();
        assert_eq!(layout.payload, 501_817);
        assert_eq!(paper.file_words().unwrap(), HEADER_WORDS + 501_817 + 1);
    }

    /// A residual file says so in version 2's form bits; a plain file is still written as
    /// version 1, word for word as before; a form, a version or int8 this build does not
    /// implement is refused by name.
    #[test]
    fn the_block_form_is_in_the_header_and_plain_files_stay_version_1() {
        let paper = Architecture::PAPER;
        let residual = Architecture { form: BlockForm::Residual, ..paper };
        let as_file = |header: [u32; HEADER_WORDS]| -> std::vec::Vec<f32> {
            header.iter().map(|&w| f32::from_bits(w)).chain([0.0]).collect()
        };
        let plain_header = header_words(&paper).unwrap();
        assert_eq!((plain_header[1], plain_header[4]), (1, 4), "version 1, word 4 the block count alone");
        let header = header_words(&residual).unwrap();
        assert_eq!((header[1], header[4]), (WEIGHTS_VERSION, 4 | 1 << 8));
        assert_eq!(read_header(&as_file(header)).unwrap().0, residual);
        assert_eq!(read_header(&as_file(plain_header)).unwrap().0, paper);
        // What the residual blocks add: a second `[16][F][F]` filter and bias a block, and the
        // skip region (block 0's unpooled `[S][S][F]`).
        let (l, p) = (residual.layout().unwrap(), paper.layout().unwrap());
        assert_eq!(l.payload - p.payload, 4 * (16 * 32 * 32 + 32));
        assert_eq!(l.conv2_weight[0], l.conv_bias[0] + 32);
        assert_eq!(l.conv_weight[1], l.conv2_bias[0] + 32);
        assert_eq!(residual.arena_len() - paper.arena_len(), 32 * 32 * 32);
        assert_eq!(residual.macs() - paper.macs(), (32 * 32 + 16 * 16 + 8 * 8 + 4 * 4) * 9 * 32 * 32);
        // Winograd saves 5 s^2 F^2 per convolution from F channels: block 0's second, both of
        // every later block's.
        assert_eq!(residual.executed_macs(), residual.macs() - 5 * 32 * 32 * (32 * 32 + 2 * (16 * 16 + 8 * 8 + 4 * 4)));
        assert_eq!(residual.executed_macs(), 7_690_496);
        let mut v1 = header;
        v1[1] = 1;
        assert_eq!(read_header(&as_file(v1)), Err(WeightsError::Architecture("blocks must be in 1..=8")));
        let mut unknown = header;
        unknown[4] = 4 | 7 << 8;
        assert_eq!(read_header(&as_file(unknown)), Err(WeightsError::Form(7)));
        assert_eq!(std::format!("{}", WeightsError::Form(7)), "block form 7 is not supported (0 = conv, 1 = residual)");
        let mut plain_as_2 = plain_header;
        plain_as_2[1] = 2;
        assert_eq!(
            read_header(&as_file(plain_as_2)),
            Err(WeightsError::Architecture("plain blocks are written as version 1"))
        );
        let mut future = header;
        future[1] = 3;
        assert_eq!(read_header(&as_file(future)), Err(WeightsError::Version(3)));
        let int8 = WeightsError::Architecture("int8 files have plain blocks only");
        assert_eq!(residual.layout_for(Precision::Int8Dense), Err(int8));
        assert_eq!(header_words_for(&residual, Precision::Int8Conv), Err(int8));
    }

    #[test]
    #[should_panic(expected = "validate the architecture first")]
    fn the_infallible_sizes_panic_rather_than_wrap() {
        let _ = Architecture { image: 4096, blocks: 1, filters: 4096, ..Architecture::PAPER }.arena_len();
    }
}
