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
//! (channels-last) and the previous move's embedding row; `fusion = relu(W_f [features, move] +
//! b_f)`; the GRU cell; `logits = W_p h' + b_p`.

pub mod format;
pub mod kernels;

pub use format::{Architecture, WeightsError};
pub use kernels::Kernels;

use super::engine::{check_step_buffers, EngineError, PerceptionEngine};
use format::{read_header, Layout, HEADER_WORDS};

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
    /// Checks the header, the length and the CRC-32 of `words` (the whole file).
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
        Ok(NativeModel { words, arch, layout })
    }

    pub fn architecture(&self) -> &Architecture {
        &self.arch
    }

    /// Bytes of the weights file.
    pub fn bytes(&self) -> usize {
        self.words.as_ref().len() * 4
    }

    fn tensor(&self, start: usize, len: usize) -> &[f32] {
        &self.words.as_ref()[start..start + len]
    }
}

/// One glimpse of the exported network, in this core. See the module docs.
pub struct NativeEngine<W, A> {
    model: NativeModel<W>,
    arena: A,
    kernels: Kernels,
}

impl<W: AsRef<[f32]>, A: AsMut<[f32]>> NativeEngine<W, A> {
    /// An engine on `model` with the arena `arena` (at least [`Architecture::arena_len`] values)
    /// and the fastest kernels this CPU has.
    pub fn new(model: NativeModel<W>, arena: A) -> Result<Self, EngineError> {
        Self::with_kernels(model, arena, Kernels::detect())
    }

    /// As [`NativeEngine::new`] with the kernels chosen by the caller ([`Kernels::Portable`]
    /// always works; [`Kernels::Avx2Fma`] is refused where the CPU lacks it).
    pub fn with_kernels(model: NativeModel<W>, mut arena: A, kernels: Kernels) -> Result<Self, EngineError> {
        let need = model.arch.arena_len();
        let found = arena.as_mut().len();
        if found < need {
            return Err(EngineError::Shape { buffer: "arena", expected: need, found });
        }
        if kernels == Kernels::Avx2Fma && Kernels::detect() != Kernels::Avx2Fma {
            return Err(EngineError::Backend("avx2-fma kernels on a CPU without AVX2 and FMA"));
        }
        Ok(NativeEngine { model, arena, kernels })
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
        let [len0, len1, _] = arch.buffers();
        let arena = &mut self.arena.as_mut()[..arch.arena_len()];
        let (first, rest) = arena.split_at_mut(len0);
        let (second, scratch) = rest.split_at_mut(len1);
        let mut buffers = [first, second];

        // The view, zero-padded, one channel.
        let input = &mut buffers[0][..(s + 2) * (s + 2)];
        input.fill(0.0);
        for (y, row) in view.chunks_exact(s).enumerate() {
            input[(y + 1) * (s + 2) + 1..][..s].copy_from_slice(row);
        }
        for i in 0..arch.blocks {
            let (side, cin) = (arch.side(i), arch.channels_in(i));
            let weight = model.tensor(layout.conv_weight[i], arch.conv_weight_len(i).unwrap_or(0));
            let bias = model.tensor(layout.conv_bias[i], f);
            let [a, b] = &mut buffers;
            let (src, dst) = if i % 2 == 0 { (&**a, &mut **b) } else { (&**b, &mut **a) };
            let out_side = arch.side(i + 1);
            let dst = &mut dst[..out_side * out_side * f];
            if i == 0 {
                kernels::conv_relu_pool(k, src, side, cin, weight, bias, f, dst, 0);
            } else {
                kernels::winograd_relu_pool(k, src, side, cin, weight, bias, f, dst, scratch);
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
        let fusion_w = model.tensor(layout.fusion_weight, u * d);
        kernels::dense(k, fusion_w, model.tensor(layout.fusion_bias, u), joined, fused, true);
        let gi_w = model.tensor(layout.gru_input_weight, 3 * h * u);
        kernels::dense(k, gi_w, model.tensor(layout.gru_input_bias, 3 * h), fused, gi, false);
        let gh_w = model.tensor(layout.gru_hidden_weight, 3 * h * h);
        kernels::dense(k, gh_w, model.tensor(layout.gru_hidden_bias, 3 * h), state, gh, false);
        next.copy_from_slice(state);
        kernels::gru_update(k, gi, gh, next);
        state.copy_from_slice(next);
        let policy_w = model.tensor(layout.policy_weight, arch.moves * h);
        kernels::dense(k, policy_w, model.tensor(layout.policy_bias, arch.moves), state, logits, false);
        Ok(())
    }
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

    const SMALL: Architecture =
        Architecture { image: 8, blocks: 2, filters: 16, moves: 5, move_embedding: 8, fusion: 16, hidden: 16 };

    #[test]
    fn portable_and_detected_kernels_agree() {
        let words = file(&SMALL, 1);
        let mut engines = [Kernels::Portable, Kernels::detect()].map(|k| {
            let model = NativeModel::new(words.as_slice()).unwrap();
            NativeEngine::with_kernels(model, std::vec![0f32; SMALL.arena_len()], k).unwrap()
        });
        let view: std::vec::Vec<f32> = (0..64).map(|i| (i % 7) as f32 / 7.0).collect();
        let mut outs = [(std::vec![0.1f32; 16], std::vec![0f32; 5]), (std::vec![0.1f32; 16], std::vec![0f32; 5])];
        for t in 0..3 {
            for (engine, (state, logits)) in engines.iter_mut().zip(outs.iter_mut()) {
                engine.step(&view, t, state, logits).unwrap();
            }
            for (a, b) in outs[0].0.iter().zip(&outs[1].0).chain(outs[0].1.iter().zip(&outs[1].1)) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        assert!(outs[0].0.iter().any(|&v| v != 0.1), "the state moved");
    }

    #[test]
    fn corrupt_short_and_undersized_are_errors() {
        let mut words = file(&SMALL, 2);
        assert!(NativeModel::new(&words[..5]).is_err());
        assert!(matches!(NativeModel::new(&words[..words.len() - 1]), Err(WeightsError::Length { .. })));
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
}
