//! The native perception engine: the exported glimpse step run in this core, on caller-provided
//! memory, with no allocation. `no_std`.
//!
//! - [`NativeModel`] checks a weights file ([`format`]) and locates its tensors; the words can be
//!   a `&'static [f32]` in flash or a host `Vec<f32>`.
//! - [`NativeEngine`] runs one glimpse in an activation arena of
//!   [`Architecture::arena_len`] values (any `AsMut<[f32]>`: a `static` [`Arena`], a stack array,
//!   a host `Vec`). The shipped architecture needs [`PAPER_ARENA`] values (56 KiB).
//!
//! The step, exactly as `perception.onnx`: per block, conv3x3 + folded BatchNorm + ReLU +
//! max-pool 2x2, fused so that the largest activation is a pooled one (block 0 by direct
//! convolution, later blocks by Winograd F(2x2, 3x3), whose 2x2 output tiles are the pooling
//! windows); the pooled features
//! (channels-last) and the previous move's embedding row; (a [`format::BlockForm::Residual`]
//! block runs its first convolution unpooled into the scratch's skip region, by direct
//! convolution in block 0 and Winograd after, then its second by Winograd reading that region
//! rectified, adding it back as the skip before the ReLU and the pooling); `fusion = relu(W_f [features, move] +
//! b_f)`; the GRU cell; `logits = W_p h' + b_p`.

pub mod format;
pub mod kernels;

pub use format::{Architecture, BlockForm, Precision, WeightsError};
pub use kernels::Kernels;

use crate::perception::{check_step_buffers, EngineError, PerceptionEngine};
use format::{read_header, Layout, ACTIVATION_SCALES, HEADER_WORDS};
use kernels::WinogradOut;

/// Arena values for [`Architecture::PAPER`].
pub const PAPER_ARENA: usize = Architecture::PAPER.arena_len();

/// A statically sized activation arena, for a `static` or the stack.
pub struct Arena<const N: usize>(pub [f32; N]);

impl<const N: usize> Arena<N> {
    pub const fn new() -> Self {
        Arena([0.0; N])
    }
}

impl<const N: usize> Default for Arena<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> AsMut<[f32]> for Arena<N> {
    fn as_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

/// A checked weights file: its architecture and where each tensor starts.
#[derive(Clone, Debug)]
pub struct NativeModel<W> {
    words: W,
    arch: Architecture,
    layout: Layout,
}

impl<W: AsRef<[f32]>> NativeModel<W> {
    /// Checks the header (its derived sizes in checked u32), the length, the CRC-32 of `words`
    /// (the whole file) and its values: every f32 weight and bias finite, every int8 row and
    /// activation scale finite and above 0 ([`format::check_values`]).
    pub fn new(words: W) -> Result<NativeModel<W>, WeightsError> {
        let all = words.as_ref();
        let (arch, layout) = read_header(all)?;
        let expected = HEADER_WORDS + layout.payload + 1;
        if all.len() != expected {
            return Err(WeightsError::Length { expected, found: all.len() });
        }
        let stored = all[expected - 1].to_bits();
        let computed = format::crc32_words(&all[..expected - 1]);
        if stored != computed {
            return Err(WeightsError::Checksum { stored, computed });
        }
        if layout.precision.int8_dense() {
            // The int8 bytes are read in place, in the file's (little-endian) byte order.
            if cfg!(target_endian = "big") {
                return Err(WeightsError::BigEndian);
            }
            let count = arch.activation_scale_count(layout.precision);
            format::check_activation_scales(&all[layout.activation_scales..][..count])?;
        }
        format::check_values(all, &arch, &layout)?;
        Ok(NativeModel { words, arch, layout })
    }

    /// How the file stores its dense layers.
    pub fn precision(&self) -> Precision {
        self.layout.precision
    }

    pub fn architecture(&self) -> &Architecture {
        &self.arch
    }

    /// Activation arena values the engine needs for this file
    /// ([`Architecture::arena_len_for`] its precision).
    pub fn arena_len(&self) -> usize {
        self.arch.arena_len_for(self.layout.precision)
    }

    /// Bytes of the weights file.
    pub fn bytes(&self) -> usize {
        self.words.as_ref().len() * 4
    }

    fn tensor(&self, start: usize, len: usize) -> &[f32] {
        &self.words.as_ref()[start..start + len]
    }

    /// `len` int8 values packed from word `start` on.
    fn int8s(&self, start: usize, len: usize) -> &[i8] {
        let words = &self.words.as_ref()[start..start + len.div_ceil(4)];
        // SAFETY: the words are borrowed for the result's lifetime and hold at least `len`
        // bytes; i8 has alignment 1 and every bit pattern is a valid i8. On a little-endian
        // target (checked in `new`) the bytes are in the file's order.
        unsafe { core::slice::from_raw_parts(words.as_ptr().cast::<i8>(), len) }
    }

    /// The activation scale `i` (0: fusion input, 1: GRU input, 2: state; in
    /// [`Precision::Int8Conv`] files `3 + b` is block `b`'s input, the view for block 0); 0 in
    /// f32 files.
    pub fn activation_scale(&self, i: usize) -> f32 {
        match self.layout.precision {
            Precision::F32 => 0.0,
            Precision::Int8Dense | Precision::Int8Conv => self.words.as_ref()[self.layout.activation_scales + i],
        }
    }

    /// One dense layer `y = W x + b` (ReLU with `relu`) whose weight, row scales and bias start
    /// at the given words, its input quantised with activation scale `input` in int8 files.
    #[allow(clippy::too_many_arguments)]
    fn dense(&self, k: Kernels, [weight, scale, bias]: [usize; 3], input: usize, x: &[f32], y: &mut [f32], relu: bool) {
        let (rows, cols) = (y.len(), x.len());
        match self.layout.precision {
            Precision::F32 => kernels::dense(k, self.tensor(weight, rows * cols), self.tensor(bias, rows), x, y, relu),
            Precision::Int8Dense | Precision::Int8Conv => kernels::dense_int8(
                k,
                self.int8s(weight, rows * cols),
                self.tensor(scale, rows),
                self.tensor(bias, rows),
                x,
                self.activation_scale(input),
                y,
                relu,
            ),
        }
    }
}

/// The largest absolute value of each dense layer's input seen since
/// [`NativeEngine::observe_activations`]: the fusion input, the GRU input, the state (the
/// export calibrates the int16 activation scales on them).
pub type ActivationRanges = [f32; ACTIVATION_SCALES];

/// The largest absolute value of each convolution block's input seen since
/// [`NativeEngine::observe_activations`] (index `b` for block `b`; block 0's input is the
/// view): the export calibrates the int8 activation scales of [`Precision::Int8Conv`] files on
/// them.
pub type ConvInputRanges = [f32; format::MAX_BLOCKS];

fn track(range: &mut f32, values: &[f32]) {
    for v in values {
        *range = range.max(v.abs());
    }
}

/// One glimpse of the exported network, in this core. See the module docs.
pub struct NativeEngine<W, A> {
    model: NativeModel<W>,
    arena: A,
    kernels: Kernels,
    ranges: Option<ActivationRanges>,
    conv_ranges: Option<ConvInputRanges>,
}

impl<W: AsRef<[f32]>, A: AsMut<[f32]>> NativeEngine<W, A> {
    /// An engine on `model` with the arena `arena` (at least [`NativeModel::arena_len`] values)
    /// and the fastest kernels this CPU has.
    pub fn new(model: NativeModel<W>, arena: A) -> Result<Self, EngineError> {
        Self::with_kernels(model, arena, Kernels::detect())
    }

    /// As [`NativeEngine::new`] with the kernels chosen by the caller (a [`Kernels`] token: the
    /// portable set, or one that detection vouched for).
    pub fn with_kernels(model: NativeModel<W>, mut arena: A, kernels: Kernels) -> Result<Self, EngineError> {
        let need = model.arena_len();
        let found = arena.as_mut().len();
        if found < need {
            return Err(EngineError::Shape { buffer: "arena", expected: need, found });
        }
        Ok(NativeEngine { model, arena, kernels, ranges: None, conv_ranges: None })
    }

    /// From now on, track the dense layers' input ranges ([`ActivationRanges`]), from zero.
    pub fn observe_activations(&mut self) {
        self.ranges = Some([0.0; ACTIVATION_SCALES]);
        self.conv_ranges = Some([0.0; format::MAX_BLOCKS]);
    }

    /// The ranges tracked since [`NativeEngine::observe_activations`] (`None` if never called).
    pub fn activation_ranges(&self) -> Option<ActivationRanges> {
        self.ranges
    }

    /// The convolution blocks' input ranges tracked since
    /// [`NativeEngine::observe_activations`] (`None` if never called).
    pub fn conv_input_ranges(&self) -> Option<ConvInputRanges> {
        self.conv_ranges
    }

    pub fn model(&self) -> &NativeModel<W> {
        &self.model
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }
}

impl<W: AsRef<[f32]>, A: AsMut<[f32]>> PerceptionEngine for NativeEngine<W, A> {
    fn hidden(&self) -> usize {
        self.model.arch.hidden
    }

    fn move_count(&self) -> usize {
        self.model.arch.moves
    }

    fn step(
        &mut self,
        view: &[f32],
        previous: usize,
        state: &mut [f32],
        logits: &mut [f32],
    ) -> Result<(), EngineError> {
        let arch = self.model.arch;
        let (s, f, h, e, u) = (arch.image, arch.filters, arch.hidden, arch.move_embedding, arch.fusion);
        check_step_buffers(s * s, h, arch.moves, view, previous, state, logits)?;
        let (model, layout, k) = (&self.model, &self.model.layout, self.kernels);
        let [len0, len1, _] = arch.buffers_for(layout.precision);
        let arena = &mut self.arena.as_mut()[..model.arena_len()];
        let (first, rest) = arena.split_at_mut(len0);
        let (second, scratch) = rest.split_at_mut(len1);
        let mut buffers = [first, second];

        // The view, zero-padded, one channel (as f32 for the f32 kernel; block 0's int8 kernel
        // quantises it itself).
        if !layout.precision.int8_conv() {
            let input = &mut buffers[0][..(s + 2) * (s + 2)];
            input.fill(0.0);
            for (y, row) in view.chunks_exact(s).enumerate() {
                input[(y + 1) * (s + 2) + 1..][..s].copy_from_slice(row);
            }
        }
        if let Some(r) = self.conv_ranges.as_mut() {
            track(&mut r[0], view);
        }
        for i in 0..arch.blocks {
            let (side, cin) = (arch.side(i), arch.channels_in(i));
            let f32_len = if layout.precision.int8_conv() { 0 } else { arch.conv_weight_len(i).unwrap_or(0) };
            let weight = model.tensor(layout.conv_weight[i], f32_len);
            let bias = model.tensor(layout.conv_bias[i], f);
            let [a, b] = &mut buffers;
            let (src, dst) = if i % 2 == 0 { (&**a, &mut **b) } else { (&**b, &mut **a) };
            let out_side = arch.side(i + 1);
            let dst = &mut dst[..out_side * out_side * f];
            if let Some(r) = self.conv_ranges.as_mut().filter(|_| i > 0) {
                track(&mut r[i], &src[..side * side * cin]);
            }
            if layout.precision.int8_conv() {
                let x_scale = model.activation_scale(ACTIVATION_SCALES + i);
                let padded = (side + 2) * (side + 2) * cin;
                let weight = model.int8s(layout.conv_weight[i], arch.int8_conv_weight_bytes(i).unwrap_or(0));
                let scales = model.tensor(layout.conv_scale[i], f);
                // Block 0 quantises the view itself, into codes with the slack its kernel reads.
                let (input, slack) = if i == 0 { (view, format::VIEW_CODE_SLACK) } else { (&src[..], 0) };
                let codes = int8_scratch(scratch, padded + slack);
                kernels::quantize_padded_i8(k, input, side, cin, 1.0 / x_scale, codes);
                codes[padded..].fill(0);
                let block = kernels::Int8Block { codes, side, cin, weight, scales, x_scale, bias, filters: f };
                if i == 0 {
                    kernels::conv0_int8_relu_pool(k, block, dst);
                } else {
                    kernels::conv_int8_relu_pool(k, block, dst);
                }
            } else if arch.form == BlockForm::Residual {
                let (skip, winograd_scratch) = scratch.split_at_mut(arch.checked_skip_len().unwrap_or(0) as usize);
                let a = &mut skip[..side * side * f];
                if i == 0 {
                    kernels::conv3x3_full(k, src, side, cin, weight, bias, f, a);
                } else {
                    kernels::winograd(k, src, side, cin, weight, bias, f, WinogradOut::Full(a), winograd_scratch);
                }
                let a = &*a;
                let second = model.tensor(layout.conv2_weight[i], arch.conv2_weight_len().unwrap_or(0));
                let bias2 = model.tensor(layout.conv2_bias[i], f);
                // The second convolution reads `a` rectified; `a` is also the skip.
                let out = WinogradOut::SkipReluPool { skip: a, out: dst };
                kernels::winograd(k, a, side, f, second, bias2, f, out, winograd_scratch);
            } else if i == 0 {
                kernels::conv_relu_pool(k, src, side, cin, weight, bias, f, dst, 0);
            } else {
                kernels::winograd(k, src, side, cin, weight, bias, f, WinogradOut::ReluPool(dst), scratch);
            }
        }

        // Features (channels-last), then the previous move's embedding row.
        let [a, b] = &mut buffers;
        let (joined, dense) = if arch.blocks % 2 == 0 { (&mut **a, &mut **b) } else { (&mut **b, &mut **a) };
        let d = arch.fusion_input();
        let joined = &mut joined[..d];
        let embedding = &mut joined[arch.features()..];
        let row = model.tensor(layout.embedding_weight + previous * e, e);
        let bias = model.tensor(layout.embedding_bias, e);
        for ((out, &w), &b) in embedding.iter_mut().zip(row).zip(bias) {
            *out = w + b;
        }
        let (fused, rest) = dense.split_at_mut(u);
        let (gi, rest) = rest.split_at_mut(3 * h);
        let (gh, rest) = rest.split_at_mut(3 * h);
        let next = &mut rest[..h];
        let l = layout;
        model.dense(k, [l.fusion_weight, l.fusion_scale, l.fusion_bias], 0, joined, fused, true);
        model.dense(k, [l.gru_input_weight, l.gru_input_scale, l.gru_input_bias], 1, fused, gi, false);
        model.dense(k, [l.gru_hidden_weight, l.gru_hidden_scale, l.gru_hidden_bias], 2, state, gh, false);
        if let Some(r) = &mut self.ranges {
            track(&mut r[0], joined);
            track(&mut r[1], fused);
            track(&mut r[2], state);
        }
        next.copy_from_slice(state);
        kernels::gru_update(k, gi, gh, next);
        state.copy_from_slice(next);
        model.dense(k, [l.policy_weight, l.policy_scale, l.policy_bias], 2, state, logits, false);
        Ok(())
    }
}

/// The first `len` bytes of the f32 scratch as int8 (the padded codes of an int8 block's input;
/// [`Architecture::buffers`] sizes the scratch for them).
fn int8_scratch(scratch: &mut [f32], len: usize) -> &mut [i8] {
    assert!(len <= scratch.len() * 4, "int8 scratch");
    // SAFETY: the bytes lie within `scratch`, which stays mutably borrowed for the result's
    // lifetime; i8 has alignment 1 and every bit pattern is a valid i8 (and an f32).
    unsafe { core::slice::from_raw_parts_mut(scratch.as_mut_ptr().cast::<i8>(), len) }
}

#[cfg(test)]
mod tests {
    use super::format::{crc32_words, header_words};
    use super::*;

    /// A small random model file.
    fn file(arch: &Architecture, seed: u32) -> std::vec::Vec<f32> {
        let mut words: std::vec::Vec<f32> = header_words(arch).unwrap().iter().map(|&w| f32::from_bits(w)).collect();
        let mut s = seed;
        for _ in 0..arch.layout().unwrap().payload {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            words.push(((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 0.3);
        }
        let crc = crc32_words(&words);
        words.push(f32::from_bits(crc));
        words
    }

    const SMALL: Architecture = Architecture {
        image: 8,
        blocks: 2,
        form: BlockForm::Conv,
        filters: 16,
        moves: 5,
        move_embedding: 8,
        fusion: 16,
        hidden: 16,
    };

    #[test]
    fn portable_and_simd_kernels_agree() {
        let words = file(&SMALL, 1);
        let view: std::vec::Vec<f32> = (0..64).map(|i| (i % 7) as f32 / 7.0).collect();
        let run = |k: Kernels| {
            let model = NativeModel::new(words.as_slice()).unwrap();
            let mut engine = NativeEngine::with_kernels(model, std::vec![0f32; SMALL.arena_len()], k).unwrap();
            let (mut state, mut logits) = (std::vec![0.1f32; 16], std::vec![0f32; 5]);
            let mut steps = std::vec::Vec::new();
            for t in 0..3 {
                engine.step(&view, t, &mut state, &mut logits).unwrap();
                steps.push((state.clone(), logits.clone()));
            }
            steps
        };
        let portable = run(Kernels::PORTABLE);
        assert!(portable[0].0.iter().any(|&v| v != 0.1), "the state moved");
        for k in kernels::sets_under_test("portable_and_simd_kernels_agree") {
            for (t, (p, s)) in portable.iter().zip(&run(k)).enumerate() {
                for (a, b) in p.0.iter().zip(&s.0).chain(p.1.iter().zip(&s.1)) {
                    assert!((a - b).abs() < 1e-5, "step {t}, portable vs {}: {a} vs {b}", k.name());
                }
            }
        }
    }

    #[test]
    fn corrupt_short_and_undersized_are_errors() {
        let mut words = file(&SMALL, 2);
        assert!(NativeModel::new(&words[..5]).is_err());
        assert!(matches!(NativeModel::new(&words[..words.len() - 1]), Err(WeightsError::Length { .. })));
        // A header whose payload word disagrees with its architecture names both numbers.
        let mut forged = words.to_vec();
        forged[10] = f32::from_bits(forged[10].to_bits() + 1);
        match NativeModel::new(forged.as_slice()) {
            Err(e @ WeightsError::Payload { declared, implied }) => {
                assert_eq!(declared, implied + 1);
                assert!(std::format!("{e}").contains(&std::format!("{declared} words")), "{e}");
            }
            other => panic!("expected a payload error, got {other:?}"),
        }
        let n = words.len();
        words[n / 2] = 9.0;
        assert!(matches!(NativeModel::new(words.as_slice()), Err(WeightsError::Checksum { .. })));
        let words = file(&SMALL, 2);
        let model = NativeModel::new(words.as_slice()).unwrap();
        assert!(NativeEngine::new(model, std::vec![0f32; 10]).is_err());
        let model = NativeModel::new(words.as_slice()).unwrap();
        let mut engine = NativeEngine::new(model, Arena::<{ SMALL.arena_len() }>::new()).unwrap();
        let (mut state, mut logits) = ([0f32; 16], [0f32; 5]);
        assert!(engine.step(&[0.0; 63], 0, &mut state, &mut logits).is_err());
        assert_eq!(
            engine.step(&[0.0; 64], 5, &mut state, &mut logits),
            Err(EngineError::MoveIndex { index: 5, moves: 5 })
        );
        engine.step(&[0.0; 64], 4, &mut state, &mut logits).unwrap();
    }

    /// `words` with word `at` set to `value` and the checksum made good again.
    fn forged(words: &[f32], at: usize, value: f32) -> std::vec::Vec<f32> {
        let mut out = words.to_vec();
        out[at] = value;
        let n = out.len();
        out[n - 1] = f32::from_bits(crc32_words(&out[..n - 1]));
        out
    }

    #[test]
    fn non_finite_weights_are_refused_naming_the_tensor() {
        use format::TensorName;
        let words = file(&SMALL, 4);
        let layout = SMALL.layout().unwrap();
        let cases = [
            (layout.fusion_weight + 3, f32::NAN, TensorName::Named("fusion.weight"), 3),
            (layout.conv_weight[1] + 7, f32::INFINITY, TensorName::ConvWeight(1), 7),
            (layout.conv_bias[0], f32::NEG_INFINITY, TensorName::ConvBias(0), 0),
            (layout.embedding_weight + 9, f32::NAN, TensorName::Named("move_embedding.weight"), 9),
            (layout.policy_bias + 4, f32::NAN, TensorName::Named("policy.bias"), 4),
        ];
        for (at, value, tensor, index) in cases {
            let e = NativeModel::new(forged(&words, at, value).as_slice()).unwrap_err();
            assert_eq!(e, WeightsError::NotFinite { tensor, index });
            assert_eq!(std::format!("{e}"), std::format!("`{tensor}` value {index} is NaN or infinite"));
        }
        assert_eq!(std::format!("{}", TensorName::ConvWeight(1)), "encoder.1.conv.weight");
        // Huge but finite weights load (what they compute is the engine's affair).
        assert!(NativeModel::new(forged(&words, layout.fusion_weight, 3e38).as_slice()).is_ok());
    }

    #[test]
    fn int8_row_scales_must_be_finite_and_positive_and_codes_are_not_floats() {
        use format::TensorName;
        let int8 = int8_file(&SMALL, &file(&SMALL, 5), 4.0);
        let layout = SMALL.layout_for(Precision::Int8Dense).unwrap();
        NativeModel::new(int8.as_slice()).unwrap();
        for bad in [f32::NAN, f32::INFINITY, 0.0, -0.5] {
            let e = NativeModel::new(forged(&int8, layout.gru_hidden_scale + 2, bad).as_slice()).unwrap_err();
            assert_eq!(e, WeightsError::RowScale { tensor: TensorName::Named("gru.hidden.weight"), row: 2 }, "{bad}");
            assert!(std::format!("{e}").contains("`gru.hidden.weight` row 2"), "{e}");
        }
        // The f32 tensors of an int8 file are checked too.
        let e = NativeModel::new(forged(&int8, layout.fusion_bias + 1, f32::NAN).as_slice()).unwrap_err();
        assert_eq!(e, WeightsError::NotFinite { tensor: TensorName::Named("fusion.bias"), index: 1 });
        // Four int8 codes whose bytes read as a NaN f32 are just codes.
        let codes = forged(&int8, layout.policy_weight, f32::from_bits(0x7FC0_0001));
        assert!(codes[layout.policy_weight].is_nan());
        NativeModel::new(codes.as_slice()).unwrap();
    }

    /// `words` (an f32 file of `arch`) whose later blocks hold real Winograd-domain filters: the
    /// transforms of random 3x3 filters, as the export writes them (a random `[16]` vector is no
    /// filter's transform, and the int8 form takes the filters back from the transforms).
    fn with_winograd_filters(arch: &Architecture, words: &[f32], seed: u32) -> std::vec::Vec<f32> {
        let (layout, f) = (arch.layout().unwrap(), arch.filters);
        let mut out = words.to_vec();
        let mut s = seed;
        // Every Winograd-domain filter: the later blocks' first, and a residual block's second.
        let mut filters = std::vec::Vec::new();
        for i in 0..arch.blocks {
            if i > 0 {
                filters.push((layout.conv_weight[i], arch.channels_in(i)));
            }
            if arch.form == BlockForm::Residual {
                filters.push((layout.conv2_weight[i], f));
            }
        }
        for (start, cin) in filters {
            for c in 0..cin {
                for o in 0..f {
                    let mut g = [0f32; 9];
                    for v in &mut g {
                        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        *v = ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 0.4;
                    }
                    for (p, u) in format::winograd_filter(&g).iter().enumerate() {
                        out[start + (p * cin + c) * f + o] = *u;
                    }
                }
            }
        }
        let n = out.len();
        out[n - 1] = f32::from_bits(crc32_words(&out[..n - 1]));
        out
    }

    /// The glimpse step of the f32 file `words` by its definition, in f64: per block, the
    /// spatial convolutions (the Winograd-domain filters taken back, [`format::winograd_filter_inverse`]),
    /// [`BlockForm`]'s formula and the pooling; then the dense layers and the GRU (gates r, z,
    /// n). Returns the new state and the logits.
    fn reference_step(
        arch: &Architecture,
        words: &[f32],
        view: &[f32],
        previous: usize,
        state: &[f32],
    ) -> (std::vec::Vec<f32>, std::vec::Vec<f32>) {
        use std::vec::Vec;
        let (l, f) = (arch.layout().unwrap(), arch.filters);
        let w = |at: usize| words[at] as f64;
        // `[9][cin][f]` spatial filters from the file, direct (block 0's first) or Winograd.
        let spatial = |start: usize, cin: usize, winograd: bool| -> Vec<f64> {
            let mut g = std::vec![0f64; 9 * cin * f];
            for c in 0..cin {
                for o in 0..f {
                    let taps: [f32; 9] = if winograd {
                        format::winograd_filter_inverse(&core::array::from_fn(|p| words[start + (p * cin + c) * f + o]))
                    } else {
                        core::array::from_fn(|k| words[start + (k * cin + c) * f + o])
                    };
                    for (k, t) in taps.iter().enumerate() {
                        g[(k * cin + c) * f + o] = *t as f64;
                    }
                }
            }
            g
        };
        let conv = |x: &[f64], side: usize, cin: usize, g: &[f64], bias: usize| -> Vec<f64> {
            let mut out = std::vec![0f64; side * side * f];
            for y in 0..side {
                for xx in 0..side {
                    for o in 0..f {
                        let mut s = w(bias + o);
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = ((y + ky).wrapping_sub(1), (xx + kx).wrapping_sub(1));
                                if iy < side && ix < side {
                                    for c in 0..cin {
                                        s += x[(iy * side + ix) * cin + c] * g[((ky * 3 + kx) * cin + c) * f + o];
                                    }
                                }
                            }
                        }
                        out[(y * side + xx) * f + o] = s;
                    }
                }
            }
            out
        };
        let mut x: Vec<f64> = view.iter().map(|&v| v as f64).collect();
        for i in 0..arch.blocks {
            let (side, cin) = (arch.side(i), arch.channels_in(i));
            let a = conv(&x, side, cin, &spatial(l.conv_weight[i], cin, i > 0), l.conv_bias[i]);
            let z = match arch.form {
                BlockForm::Conv => a,
                BlockForm::Residual => {
                    let rectified: Vec<f64> = a.iter().map(|v| v.max(0.0)).collect();
                    let c = conv(&rectified, side, f, &spatial(l.conv2_weight[i], f, true), l.conv2_bias[i]);
                    a.iter().zip(&c).map(|(a, c)| a + c).collect()
                }
            };
            let os = side / 2;
            x = std::vec![0f64; os * os * f];
            for py in 0..os {
                for px in 0..os {
                    for o in 0..f {
                        let at = |y: usize, xx: usize| z[(y * side + xx) * f + o];
                        let m = at(2 * py, 2 * px)
                            .max(at(2 * py, 2 * px + 1))
                            .max(at(2 * py + 1, 2 * px))
                            .max(at(2 * py + 1, 2 * px + 1));
                        x[(py * os + px) * f + o] = m.max(0.0);
                    }
                }
            }
        }
        let (e, u, h, m) = (arch.move_embedding, arch.fusion, arch.hidden, arch.moves);
        x.extend((0..e).map(|j| w(l.embedding_weight + previous * e + j) + w(l.embedding_bias + j)));
        let dense = |weight: usize, bias: usize, input: &[f64], rows: usize| -> Vec<f64> {
            (0..rows)
                .map(|r| {
                    w(bias + r)
                        + input.iter().enumerate().map(|(c, v)| w(weight + r * input.len() + c) * v).sum::<f64>()
                })
                .collect()
        };
        let fused: Vec<f64> = dense(l.fusion_weight, l.fusion_bias, &x, u).iter().map(|v| v.max(0.0)).collect();
        let state64: Vec<f64> = state.iter().map(|&v| v as f64).collect();
        let gi = dense(l.gru_input_weight, l.gru_input_bias, &fused, 3 * h);
        let gh = dense(l.gru_hidden_weight, l.gru_hidden_bias, &state64, 3 * h);
        let sigmoid = |v: f64| 1.0 / (1.0 + (-v).exp());
        let next: Vec<f64> = (0..h)
            .map(|j| {
                let (r, z) = (sigmoid(gi[j] + gh[j]), sigmoid(gi[h + j] + gh[h + j]));
                let n = (gi[2 * h + j] + r * gh[2 * h + j]).tanh();
                n + z * (state64[j] - n)
            })
            .collect();
        let logits = dense(l.policy_weight, l.policy_bias, &next, m);
        (next.iter().map(|&v| v as f32).collect(), logits.iter().map(|&v| v as f32).collect())
    }

    /// A residual file runs on every kernel set as its definition says ([`reference_step`]),
    /// three glimpses in a row; so does a plain file of the same sizes (the reference checked
    /// against the engine's shipped form).
    #[test]
    fn residual_engine_matches_the_definition_on_every_kernel_set() {
        let residual = Architecture { image: 16, form: BlockForm::Residual, ..SMALL };
        let plain = Architecture { image: 16, ..SMALL };
        let views: std::vec::Vec<std::vec::Vec<f32>> =
            (0..3).map(|v| (0..256).map(|i| ((i * 7 + v * 13) % 17) as f32 / 17.0).collect()).collect();
        for arch in [residual, plain] {
            let words = with_winograd_filters(&arch, &file(&arch, 9), 4);
            for k in kernels::all_sets("residual_engine_matches_the_definition_on_every_kernel_set") {
                let model = NativeModel::new(words.as_slice()).unwrap();
                assert_eq!(model.architecture().form, arch.form);
                let mut engine = NativeEngine::with_kernels(model, std::vec![0f32; arch.arena_len()], k).unwrap();
                let (mut state, mut logits) = (std::vec![0.1f32; 16], std::vec![0f32; 5]);
                for (t, view) in views.iter().enumerate() {
                    let (want_state, want_logits) = reference_step(&arch, &words, view, t, &state);
                    engine.step(view, t, &mut state, &mut logits).unwrap();
                    for (got, want) in state.iter().zip(&want_state).chain(logits.iter().zip(&want_logits)) {
                        assert!(
                            (got - want).abs() < 1e-4,
                            "{:?} on {}, glimpse {t}: {got} vs {want}",
                            arch.form,
                            k.name()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn int8_conv_engine_follows_the_f32_engine() {
        use format::TensorName;
        const MID: Architecture = Architecture { image: 16, blocks: 3, ..SMALL };
        let g: [f32; 9] = [0.3, -0.2, 0.1, 0.05, 0.9, -0.4, 0.0, 0.25, -0.7];
        for (a, b) in format::winograd_filter_inverse(&format::winograd_filter(&g)).iter().zip(&g) {
            assert!((a - b).abs() < 1e-6, "the inverse transform: {a} vs {b}");
        }
        let words = with_winograd_filters(&MID, &file(&MID, 7), 8);
        let views: std::vec::Vec<std::vec::Vec<f32>> =
            (0..3).map(|v| (0..256).map(|i| ((i * 7 + v * 13) % 17) as f32 / 17.0).collect()).collect();
        // Calibrate as the export does, on the views to come.
        let mut f32_engine = NativeEngine::new(
            NativeModel::new(words.as_slice()).unwrap(),
            std::vec![0f32; MID.arena_len_for(Precision::Int8Conv)],
        )
        .unwrap();
        f32_engine.observe_activations();
        let (mut state, mut logits) = (std::vec![0f32; 16], std::vec![0f32; 5]);
        for (t, view) in views.iter().enumerate() {
            f32_engine.step(view, t, &mut state, &mut logits).unwrap();
        }
        let (ranges, conv) = (f32_engine.activation_ranges().unwrap(), f32_engine.conv_input_ranges().unwrap());
        assert!(conv[..3].iter().all(|&r| r > 0.0) && conv[3] == 0.0, "block inputs tracked: {conv:?}");
        let scales = [
            ranges[0] / 16384.0,
            ranges[1] / 16384.0,
            1.0 / 32767.0,
            conv[0] / 127.0,
            conv[1] / 127.0,
            conv[2] / 127.0,
        ];
        let mut int8 = std::vec![0f32; MID.file_words_for(Precision::Int8Conv).unwrap()];
        format::quantize_file_as(&words, Precision::Int8Conv, &scales, &mut int8).unwrap();
        assert!(int8.len() < MID.file_words_for(Precision::Int8Dense).unwrap(), "int8 filters are smaller");
        let model = NativeModel::new(int8.as_slice()).unwrap();
        assert_eq!((model.precision(), model.precision().name()), (Precision::Int8Conv, "int8-conv"));
        assert_eq!(model.activation_scale(5), scales[5]);

        let mut sets = std::vec![Kernels::PORTABLE];
        sets.extend(kernels::sets_under_test("int8_conv_engine_follows_the_f32_engine"));
        let run = |k: Kernels| {
            let model = NativeModel::new(int8.as_slice()).unwrap();
            let mut engine =
                NativeEngine::with_kernels(model, std::vec![0f32; MID.arena_len_for(Precision::Int8Conv)], k).unwrap();
            let (mut state, mut logits) = (std::vec![0f32; 16], std::vec![0f32; 5]);
            let mut steps = std::vec::Vec::new();
            for (t, view) in views.iter().enumerate() {
                engine.step(view, t, &mut state, &mut logits).unwrap();
                steps.push((state.clone(), logits.clone()));
            }
            steps
        };
        let portable = run(Kernels::PORTABLE);
        let mut reference = (std::vec![0f32; 16], std::vec![0f32; 5]);
        let mut f32_engine = NativeEngine::new(
            NativeModel::new(words.as_slice()).unwrap(),
            std::vec![0f32; MID.arena_len_for(Precision::Int8Conv)],
        )
        .unwrap();
        for (t, view) in views.iter().enumerate() {
            f32_engine.step(view, t, &mut reference.0, &mut reference.1).unwrap();
            let (p, r) = (&portable[t], &reference);
            let scale = r.1.iter().chain(&r.0).fold(0f32, |a, v| a.max(v.abs())).max(1.0);
            for (a, b) in p.0.iter().zip(&r.0).chain(p.1.iter().zip(&r.1)) {
                assert!((a - b).abs() < 0.03 * scale, "step {t}: int8-conv {a} vs f32 {b}");
            }
            assert_ne!(p.1, r.1, "the int8 path really ran");
        }
        for &k in &sets[1..] {
            for (t, (p, s)) in portable.iter().zip(&run(k)).enumerate() {
                for (a, b) in p.0.iter().zip(&s.0).chain(p.1.iter().zip(&s.1)) {
                    assert!((a - b).abs() < 1e-5, "step {t}, portable vs {}: {a} vs {b}", k.name());
                }
            }
        }

        // Refusals: a zero channel scale names the block; the wrong number of activation scales;
        // filters that are no multiple of 4.
        let layout = MID.layout_for(Precision::Int8Conv).unwrap();
        let e = NativeModel::new(forged(&int8, layout.conv_scale[2] + 3, 0.0).as_slice()).unwrap_err();
        assert_eq!(e, WeightsError::RowScale { tensor: TensorName::ConvWeight(2), row: 3 });
        let e = NativeModel::new(forged(&int8, layout.activation_scales + 5, -1.0).as_slice()).unwrap_err();
        assert!(matches!(e, WeightsError::Architecture(_)), "{e}");
        // Block 0's unused fourth tap of a kernel row must be a zero code.
        let pad = f32::from_bits(int8[layout.conv_weight[0] + 5].to_bits() | 0x0100_0000);
        let e = NativeModel::new(forged(&int8, layout.conv_weight[0] + 5, pad).as_slice()).unwrap_err();
        assert_eq!(e, WeightsError::PadCode { tensor: TensorName::ConvWeight(0), index: 23 });
        assert!(format::quantize_file_as(&words, Precision::Int8Conv, &scales[..3], &mut int8).is_err());
        assert!(format::quantize_file_as(&words, Precision::F32, &[], &mut int8).is_err());
        // The scratch holds block 1's padded codes where they outgrow the Winograd scratch.
        let paper = Architecture::PAPER;
        assert_eq!(paper.arena_len_for(Precision::Int8Conv), paper.arena_len());
        let wide = Architecture { image: 64, ..paper };
        assert_eq!(wide.arena_len_for(Precision::Int8Conv) - wide.arena_len(), 34 * 34 * 32 / 4 - 128 * 32);
        let odd = Architecture { filters: 6, ..MID };
        assert!(odd.layout_for(Precision::Int8Conv).is_err());
        assert!(odd.layout_for(Precision::Int8Dense).is_ok());
    }

    /// The int8 form of `words` with activation scales for inputs up to `range`.
    fn int8_file(arch: &Architecture, words: &[f32], range: f32) -> std::vec::Vec<f32> {
        let mut out = std::vec![0f32; arch.file_words_for(Precision::Int8Dense).unwrap()];
        let scales = [range / 16384.0, range / 16384.0, 1.0 / 32767.0];
        format::quantize_file(words, scales, &mut out).unwrap();
        out
    }

    #[test]
    fn int8_engine_follows_the_f32_engine() {
        let words = file(&SMALL, 3);
        // Calibrate as the export does: the f32 engine's dense inputs on the views to come.
        let view: std::vec::Vec<f32> = (0..64).map(|i| ((i * 5) % 11) as f32 / 11.0).collect();
        let mut f32_engine =
            NativeEngine::new(NativeModel::new(words.as_slice()).unwrap(), std::vec![0f32; SMALL.arena_len()]).unwrap();
        f32_engine.observe_activations();
        let (mut state, mut logits) = (std::vec![0f32; 16], std::vec![0f32; 5]);
        for t in 0..3 {
            f32_engine.step(&view, t, &mut state, &mut logits).unwrap();
        }
        let ranges = f32_engine.activation_ranges().unwrap();
        assert!(ranges.iter().all(|&r| r > 0.0), "{ranges:?}");
        let int8 = int8_file(&SMALL, &words, ranges[0].max(ranges[1]) * 2.0);
        let model = NativeModel::new(int8.as_slice()).unwrap();
        assert_eq!(model.precision(), Precision::Int8Dense);
        assert!(model.bytes() < words.len() * 4, "smaller than the f32 file");
        let mut sets = std::vec![Kernels::PORTABLE];
        sets.extend(kernels::sets_under_test("int8_engine_follows_the_f32_engine"));
        let mut engines: std::vec::Vec<_> = sets
            .iter()
            .map(|&k| {
                NativeEngine::with_kernels(
                    NativeModel::new(int8.as_slice()).unwrap(),
                    std::vec![0f32; SMALL.arena_len()],
                    k,
                )
                .unwrap()
            })
            .collect();
        let mut reference = (std::vec![0f32; 16], std::vec![0f32; 5]);
        let mut outs = std::vec![(std::vec![0f32; 16], std::vec![0f32; 5]); sets.len()];
        for t in 0..3 {
            f32_engine.step(&view, t, &mut reference.0, &mut reference.1).unwrap();
            for (engine, (state, logits)) in engines.iter_mut().zip(outs.iter_mut()) {
                engine.step(&view, t, state, logits).unwrap();
            }
            let scale = reference.1.iter().fold(0f32, |a, v| a.max(v.abs()));
            for (k, out) in sets.iter().zip(&outs).skip(1) {
                for (a, b) in outs[0].0.iter().zip(&out.0).chain(outs[0].1.iter().zip(&out.1)) {
                    assert!((a - b).abs() < 1e-5, "portable and {} int8 kernels: {a} vs {b}", k.name());
                }
            }
            for (a, r) in outs[0].0.iter().zip(&reference.0).chain(outs[0].1.iter().zip(&reference.1)) {
                assert!((a - r).abs() < 0.02 * scale.max(1.0), "int8 {a} vs f32 {r}");
            }
        }
        assert_ne!(outs[0].1, reference.1, "the int8 path really ran");
        // A corrupt int8 file is refused like an f32 one; bad activation scales too.
        let mut bad = int8.clone();
        let n = bad.len();
        bad[n / 2] = f32::from_bits(bad[n / 2].to_bits() ^ 1);
        assert!(matches!(NativeModel::new(bad.as_slice()), Err(WeightsError::Checksum { .. })));
        let mut out = std::vec![0f32; int8.len()];
        assert!(format::quantize_file(&words, [0.0, 1.0, 1.0], &mut out).is_err());
        assert!(format::quantize_file(&int8, [1.0; 3], &mut out).is_err(), "an int8 file is not quantised again");
        assert!(format::quantize_file(&words, [1.0; 3], &mut out[1..]).is_err());
    }
}
