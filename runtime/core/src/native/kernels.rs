//! The native engine's kernels. None allocates; each works in the buffers it is given.
//!
//! Several implementations of each, chosen once at run time ([`Kernels::detect`]):
//! - [`Kernels::PORTABLE`]: plain Rust that runs anywhere (through the compiler's vectorizer);
//! - AVX2 + FMA (x86-64 only, [`Kernels::avx2_fma`]): intrinsics, used when the CPU and the OS
//!   support them. Detection uses `cpuid` and `xgetbv` directly, so it works under `no_std`.
//! - NEON (AArch64 only, [`Kernels::neon`]): intrinsics. NEON is part of every AArch64 target
//!   that has floating point (the `-softfloat` ones excepted, where this set does not exist), so
//!   no detection is needed. [`Kernels::neon_dot_unchecked`] also vouches for the dot-product
//!   instructions (FEAT_DotProd), which the core cannot detect without an OS: the host runtime
//!   asks `is_aarch64_feature_detected!("dotprod")`, a firmware knows its core. The dot-product
//!   set adds the int8 convolutions ([`conv_int8_relu_pool`], weights element type 2) and the
//!   int8 dense layers ([`dense_int8`]: each int16 activation split into two bytes) on `sdot`;
//!   for the rest it runs the NEON kernels.
//!
//! [`Kernels`] is a token: safe code gets one only from detection (or the portable set), so no
//! safe call can run instructions the CPU lacks. A firmware that knows its core without asking
//! uses the `unsafe` [`Kernels::avx2_fma_unchecked`] or [`Kernels::neon_dot_unchecked`].
//!
//! Layouts: activations are channels-last (`[y][x][c]`), convolution inputs zero-padded by one
//! pixel; convolution weights `[ky][kx][c_in][c_out]`; dense weights row-major `[out][in]`.

/// Which kernel implementation runs: a token that only CPU detection (or the portable set, or an
/// `unsafe` promise) creates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Kernels(Set);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Set {
    /// Plain Rust.
    Portable,
    /// x86-64 AVX2 + FMA.
    Avx2Fma,
    /// AArch64 NEON (Advanced SIMD).
    Neon,
    /// AArch64 NEON and the dot-product instructions (FEAT_DotProd).
    NeonDot,
}

impl Kernels {
    /// Plain Rust, on any CPU.
    pub const PORTABLE: Kernels = Kernels(Set::Portable);

    /// The fastest implementation this CPU supports that the core can detect on its own: AVX2 +
    /// FMA where present on x86-64, NEON on AArch64 (dot products need
    /// [`Kernels::neon_dot_unchecked`]), else the portable set.
    pub fn detect() -> Kernels {
        Kernels::avx2_fma().or(Kernels::neon()).unwrap_or(Kernels::PORTABLE)
    }

    /// The AVX2 + FMA kernels, where this CPU and its OS support them.
    pub fn avx2_fma() -> Option<Kernels> {
        #[cfg(target_arch = "x86_64")]
        {
            if x86::avx2_fma_supported() {
                return Some(Kernels(Set::Avx2Fma));
            }
        }
        None
    }

    /// The AVX2 + FMA kernels without asking the CPU.
    ///
    /// # Safety
    ///
    /// The program must run on an x86-64 CPU with AVX2 and FMA, and an OS that saves the AVX
    /// registers: every kernel call with this token executes those instructions.
    pub const unsafe fn avx2_fma_unchecked() -> Kernels {
        Kernels(Set::Avx2Fma)
    }

    /// The NEON kernels, on AArch64 targets that have NEON (all but the `-softfloat` ones; the
    /// target, not the CPU, decides, so this is known when compiling).
    pub const fn neon() -> Option<Kernels> {
        if cfg!(all(target_arch = "aarch64", target_feature = "neon")) {
            Some(Kernels(Set::Neon))
        } else {
            None
        }
    }

    /// The NEON kernels with the dot-product instructions, without asking the CPU (the core
    /// cannot: AArch64 keeps its feature registers from user code unless the OS emulates them).
    /// The host runtime calls this after `std::arch::is_aarch64_feature_detected!("dotprod")`; a
    /// firmware, when its core has them (Cortex-A55, A76 and later; not the A53 or A72).
    ///
    /// # Safety
    ///
    /// The program must run on an AArch64 CPU with FEAT_DotProd (`sdot`/`udot`): kernel calls
    /// with this token may execute those instructions.
    pub const unsafe fn neon_dot_unchecked() -> Kernels {
        Kernels(Set::NeonDot)
    }

    /// Name for reports.
    pub const fn name(self) -> &'static str {
        match self.0 {
            Set::Portable => "portable",
            Set::Avx2Fma => "avx2-fma",
            Set::Neon => "neon",
            Set::NeonDot => "neon-dot",
        }
    }

    /// Whether these are the AVX2 + FMA kernels (the token vouches for the CPU).
    #[cfg(target_arch = "x86_64")]
    const fn avx2(self) -> bool {
        matches!(self.0, Set::Avx2Fma)
    }

    /// Whether these are NEON kernels, with or without dot products. Tokens for them exist on any
    /// target (through `neon_dot_unchecked`), so the target must have NEON as well.
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    const fn uses_neon(self) -> bool {
        matches!(self.0, Set::Neon | Set::NeonDot)
    }
}

/// The pooled side of a block whose input side is `side`.
const fn pooled(side: usize) -> usize {
    side / 2
}

const SIZE_OVERFLOW: &str = "a kernel buffer size overflows usize";

/// The product of `factors`, panicking on overflow: a buffer check whose size wrapped would pass
/// with too small a buffer, and the SIMD kernels then read past it.
fn size(factors: &[usize]) -> usize {
    factors.iter().try_fold(1usize, |a, &f| a.checked_mul(f)).expect(SIZE_OVERFLOW)
}

/// `a + b`, panicking on overflow (see [`size`]).
fn plus(a: usize, b: usize) -> usize {
    a.checked_add(b).expect(SIZE_OVERFLOW)
}

/// Fused conv3x3 (stride 1, pad 1) + bias + ReLU + max-pool 2x2 (stride 2).
///
/// - `input`: `[side + 2][side + 2][cin]`, zero border;
/// - `weight`: `[3][3][cin][filters]`, `bias`: `[filters]`;
/// - `out`: `[side/2 + 2*pad][side/2 + 2*pad][filters]`; the pooled values go to the interior
///   (the border is left as it is, so a zeroed buffer stays a padded input for the next block).
///
/// ReLU and max commute and the bias is per channel, so each pooled value is
/// `max(0, max(conv over its 2x2 window) + bias)`: the unpooled activations never exist.
#[allow(clippy::too_many_arguments)]
pub fn conv_relu_pool(
    kernels: Kernels,
    input: &[f32],
    side: usize,
    cin: usize,
    weight: &[f32],
    bias: &[f32],
    filters: usize,
    out: &mut [f32],
    pad: usize,
) {
    let os = pooled(side);
    let ow = plus(os, size(&[2, pad]));
    assert!(input.len() >= size(&[plus(side, 2), side + 2, cin]), "conv input buffer");
    assert!(weight.len() >= size(&[9, cin, filters]) && bias.len() >= filters, "conv weights");
    assert!(out.len() >= size(&[ow, ow, filters]), "conv output buffer");
    #[cfg(target_arch = "x86_64")]
    if kernels.avx2() && filters % 16 == 0 {
        // SAFETY: the token vouches for AVX2 and FMA (detected, or promised by the caller of
        // `avx2_fma_unchecked`); every access is within the lengths asserted above.
        unsafe { x86::conv_relu_pool(input, side, cin, weight, bias, filters, out, pad) };
        return;
    }
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    if kernels.uses_neon() && filters % 16 == 0 {
        // SAFETY: the target has NEON; every access is within the lengths asserted above.
        unsafe { neon::conv_relu_pool(input, side, cin, weight, bias, filters, out, pad) };
        return;
    }
    let _ = kernels;
    conv_relu_pool_portable(input, side, cin, weight, bias, filters, out, pad);
}

#[allow(clippy::too_many_arguments)]
fn conv_relu_pool_portable(
    input: &[f32],
    side: usize,
    cin: usize,
    weight: &[f32],
    bias: &[f32],
    filters: usize,
    out: &mut [f32],
    pad: usize,
) {
    const LANES: usize = 8;
    let (os, iw) = (pooled(side), side + 2);
    let ow = os + 2 * pad;
    for py in 0..os {
        for px in 0..os {
            let mut cb = 0;
            while cb < filters {
                let width = LANES.min(filters - cb);
                let mut acc = [[0f32; LANES]; 4];
                for ky in 0..3 {
                    for kx in 0..3 {
                        let taps = &weight[(ky * 3 + kx) * cin * filters..];
                        for (d, a) in acc.iter_mut().enumerate() {
                            let (y, x) = (2 * py + d / 2 + ky, 2 * px + d % 2 + kx);
                            let pixel = &input[(y * iw + x) * cin..][..cin];
                            for (ci, &v) in pixel.iter().enumerate() {
                                let w = &taps[ci * filters + cb..][..width];
                                for j in 0..width {
                                    a[j] += v * w[j];
                                }
                            }
                        }
                    }
                }
                let o = &mut out[((py + pad) * ow + px + pad) * filters + cb..][..width];
                for j in 0..width {
                    let m = acc[0][j].max(acc[1][j]).max(acc[2][j]).max(acc[3][j]);
                    o[j] = (m + bias[cb + j]).max(0.0);
                }
                cb += width;
            }
        }
    }
}

/// What a Winograd convolution writes ([`winograd`]), the bias added to every output.
pub enum WinogradOut<'a> {
    /// Each 2x2 window's `max(0, max(y) + bias)`, `[side/2][side/2][filters]` (the plain
    /// block).
    ReluPool(&'a mut [f32]),
    /// Every output `y + bias`, unpooled: `[side][side][filters]` (a residual block's first
    /// convolution).
    Full(&'a mut [f32]),
    /// The convolution of the input rectified (`max(0, x)`), then each 2x2 window's
    /// `max(0, max(y + skip) + bias)`, `skip` `[side][side][filters]`, into `out`
    /// `[side/2][side/2][filters]`: a residual block's second convolution, whose input is its
    /// first's unrectified output, which is also the skip.
    SkipReluPool { skip: &'a [f32], out: &'a mut [f32] },
}

/// [`WinogradOut`]'s cases, as the kernels' const parameter.
const POOL: u8 = 0;
const FULL: u8 = 1;
const SKIP_POOL: u8 = 2;

/// A conv3x3 (stride 1, pad 1) + bias by Winograd F(2x2, 3x3), written as `out` says.
///
/// - `input`: `[side][side][cin]`, no border (the zero padding is implied);
/// - `u`: the filters in the Winograd domain, `[16][cin][filters]` (`format::winograd_filter`);
///   `bias`: `[filters]`;
/// - `scratch`: at least `16 * WINOGRAD_TILES * (cin + filters)` values.
///
/// Per 2x2 output tile: `V = Bᵀ d B` of its 4x4 input patch per channel, `M = Σ_c U_c ⊙ V_c` (16
/// small matrix products over the channels), `Y = Aᵀ M A`; a pooled output takes the tile as its
/// window, so the unpooled activations never exist. The AVX2 set runs every output; the NEON
/// set runs [`WinogradOut::ReluPool`], and the portable set the residual outputs on AArch64.
#[allow(clippy::too_many_arguments)]
pub fn winograd(
    kernels: Kernels,
    input: &[f32],
    side: usize,
    cin: usize,
    u: &[f32],
    bias: &[f32],
    filters: usize,
    out: WinogradOut,
    scratch: &mut [f32],
) {
    let os = pooled(side);
    assert!(input.len() >= size(&[side, side, cin]), "winograd input buffer");
    assert!(u.len() >= size(&[16, cin, filters]) && bias.len() >= filters, "winograd weights");
    assert!(scratch.len() >= size(&[16, TILES, plus(cin, filters)]), "winograd scratch");
    let (mode, out, skip): (u8, &mut [f32], &[f32]) = match out {
        WinogradOut::ReluPool(out) => (POOL, out, &[]),
        WinogradOut::Full(out) => (FULL, out, &[]),
        WinogradOut::SkipReluPool { skip, out } => {
            assert!(skip.len() >= size(&[side, side, filters]), "winograd skip buffer");
            (SKIP_POOL, out, skip)
        }
    };
    let out_side = if mode == FULL { side } else { os };
    assert!(out.len() >= size(&[out_side, out_side, filters]), "winograd output buffer");
    #[cfg(target_arch = "x86_64")]
    if kernels.avx2() && filters % 16 == 0 && cin % 8 == 0 {
        // SAFETY: the token vouches for AVX2 and FMA (detected, or promised by the caller of
        // `avx2_fma_unchecked`); every access is within the lengths asserted above.
        unsafe {
            match mode {
                POOL => x86::winograd::<POOL>(input, side, cin, u, bias, filters, out, skip, scratch),
                FULL => x86::winograd::<FULL>(input, side, cin, u, bias, filters, out, skip, scratch),
                _ => x86::winograd::<SKIP_POOL>(input, side, cin, u, bias, filters, out, skip, scratch),
            }
        }
        return;
    }
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    if kernels.uses_neon() && filters % 16 == 0 && cin % 4 == 0 && mode == POOL {
        // SAFETY: the target has NEON; every access is within the lengths asserted above.
        unsafe { neon::winograd_relu_pool(input, side, cin, u, bias, filters, out, scratch) };
        return;
    }
    let _ = kernels;
    match mode {
        POOL => winograd_portable::<POOL>(input, side, cin, u, bias, filters, out, skip, scratch),
        FULL => winograd_portable::<FULL>(input, side, cin, u, bias, filters, out, skip, scratch),
        _ => winograd_portable::<SKIP_POOL>(input, side, cin, u, bias, filters, out, skip, scratch),
    }
}

/// An unpooled conv3x3 (stride 1, pad 1) + bias, no ReLU, by direct convolution: `input`
/// `[side + 2][side + 2][cin]` with a zero border, `weight` `[3][3][cin][filters]`, into `out`
/// `[side][side][filters]`: a residual block 0's first convolution (one input channel). AVX2
/// where the filters are a multiple of 16; otherwise (NEON included) portable.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_full(
    kernels: Kernels,
    input: &[f32],
    side: usize,
    cin: usize,
    weight: &[f32],
    bias: &[f32],
    filters: usize,
    out: &mut [f32],
) {
    let iw = plus(side, 2);
    assert!(input.len() >= size(&[iw, iw, cin]), "conv input buffer");
    assert!(weight.len() >= size(&[9, cin, filters]) && bias.len() >= filters, "conv weights");
    assert!(out.len() >= size(&[side, side, filters]), "conv output buffer");
    #[cfg(target_arch = "x86_64")]
    if kernels.avx2() && filters % 16 == 0 {
        // SAFETY: the token vouches for AVX2 and FMA (detected, or promised by the caller of
        // `avx2_fma_unchecked`); every access is within the lengths asserted above.
        unsafe { x86::conv3x3_full(input, side, cin, weight, bias, filters, out) };
        return;
    }
    let _ = kernels;
    for y in 0..side {
        for x in 0..side {
            let o = &mut out[(y * side + x) * filters..][..filters];
            o.copy_from_slice(&bias[..filters]);
            for ky in 0..3 {
                for kx in 0..3 {
                    let pixel = &input[((y + ky) * iw + x + kx) * cin..][..cin];
                    for (c, &v) in pixel.iter().enumerate() {
                        let w = &weight[((ky * 3 + kx) * cin + c) * filters..][..filters];
                        for (a, &w) in o.iter_mut().zip(w) {
                            *a += v * w;
                        }
                    }
                }
            }
        }
    }
}

const TILES: usize = super::format::WINOGRAD_TILES;

/// `Bᵀ d B` of a 4x4 patch (row-major), `Bᵀ = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]`.
#[inline(always)]
fn input_transform(d: &[f32; 16]) -> [f32; 16] {
    let mut t = [0f32; 16];
    for c in 0..4 {
        t[c] = d[c] - d[8 + c];
        t[4 + c] = d[4 + c] + d[8 + c];
        t[8 + c] = d[8 + c] - d[4 + c];
        t[12 + c] = d[4 + c] - d[12 + c];
    }
    let mut v = [0f32; 16];
    for r in 0..4 {
        let row = &t[4 * r..4 * r + 4];
        v[4 * r] = row[0] - row[2];
        v[4 * r + 1] = row[1] + row[2];
        v[4 * r + 2] = row[2] - row[1];
        v[4 * r + 3] = row[1] - row[3];
    }
    v
}

/// `Aᵀ m A`'s four values `[y00, y01, y10, y11]` (output row, column), `Aᵀ =
/// [[1,1,1,0],[0,1,-1,-1]]`.
#[inline(always)]
fn output_tile(m: &[f32; 16]) -> [f32; 4] {
    let mut s0 = [0f32; 4];
    let mut s1 = [0f32; 4];
    for j in 0..4 {
        s0[j] = m[j] + m[4 + j] + m[8 + j];
        s1[j] = m[4 + j] - m[8 + j] - m[12 + j];
    }
    [s0[0] + s0[1] + s0[2], s0[1] - s0[2] - s0[3], s1[0] + s1[1] + s1[2], s1[1] - s1[2] - s1[3]]
}

/// The flat offsets, in a `[side][side][filters]` buffer, of channel `co` at tile `(py, px)`'s
/// four outputs, in [`output_tile`]'s order.
#[inline(always)]
fn tile_offsets(side: usize, filters: usize, py: usize, px: usize, co: usize) -> [usize; 4] {
    let at = |y: usize, x: usize| (y * side + x) * filters + co;
    [at(2 * py, 2 * px), at(2 * py, 2 * px + 1), at(2 * py + 1, 2 * px), at(2 * py + 1, 2 * px + 1)]
}

#[allow(clippy::too_many_arguments)]
fn winograd_portable<const MODE: u8>(
    input: &[f32],
    side: usize,
    cin: usize,
    u: &[f32],
    bias: &[f32],
    filters: usize,
    out: &mut [f32],
    skip: &[f32],
    scratch: &mut [f32],
) {
    let os = pooled(side);
    let tiles = os * os;
    let (v, rest) = scratch.split_at_mut(16 * TILES * cin);
    let m = &mut rest[..16 * TILES * filters];
    let mut t0 = 0;
    while t0 < tiles {
        let nt = TILES.min(tiles - t0);
        for t in 0..TILES {
            let (py, px) = ((t0 + t) / os, (t0 + t) % os);
            for c in 0..cin {
                let mut d = [0f32; 16];
                if t < nt {
                    for r in 0..4 {
                        let y = (2 * py + r).wrapping_sub(1);
                        for col in 0..4 {
                            let x = (2 * px + col).wrapping_sub(1);
                            if y < side && x < side {
                                let v = input[(y * side + x) * cin + c];
                                d[4 * r + col] = if MODE == SKIP_POOL { v.max(0.0) } else { v };
                            }
                        }
                    }
                }
                let vt = input_transform(&d);
                for (xi, value) in vt.iter().enumerate() {
                    v[(xi * TILES + t) * cin + c] = *value;
                }
            }
        }
        for xi in 0..16 {
            for t in 0..TILES {
                let acc = &mut m[(xi * TILES + t) * filters..][..filters];
                acc.fill(0.0);
                for c in 0..cin {
                    let x = v[(xi * TILES + t) * cin + c];
                    let w = &u[(xi * cin + c) * filters..][..filters];
                    for (a, &w) in acc.iter_mut().zip(w) {
                        *a += x * w;
                    }
                }
            }
        }
        for t in 0..nt {
            let (py, px) = ((t0 + t) / os, (t0 + t) % os);
            for co in 0..filters {
                let mut mt = [0f32; 16];
                for (xi, value) in mt.iter_mut().enumerate() {
                    *value = m[(xi * TILES + t) * filters + co];
                }
                let y = output_tile(&mt);
                let at = tile_offsets(side, filters, py, px, co);
                match MODE {
                    POOL => out[(t0 + t) * filters + co] = (y[0].max(y[1]).max(y[2]).max(y[3]) + bias[co]).max(0.0),
                    FULL => {
                        for (&i, v) in at.iter().zip(y) {
                            out[i] = v + bias[co];
                        }
                    }
                    _ => {
                        let z: [f32; 4] = core::array::from_fn(|k| y[k] + skip[at[k]]);
                        out[(t0 + t) * filters + co] = (z[0].max(z[1]).max(z[2]).max(z[3]) + bias[co]).max(0.0);
                    }
                }
            }
        }
        t0 += TILES;
    }
}

/// `y = W x + b` (then `max(0, y)` with `relu`), `W` row-major `[y.len()][x.len()]`.
pub fn dense(kernels: Kernels, weight: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
    let (rows, cols) = (y.len(), x.len());
    assert!(weight.len() >= size(&[rows, cols]) && bias.len() >= rows, "dense weights");
    #[cfg(target_arch = "x86_64")]
    if kernels.avx2() && cols % 16 == 0 {
        // SAFETY: the token vouches for AVX2 and FMA (detected, or promised by the caller of
        // `avx2_fma_unchecked`); the lengths are asserted above.
        unsafe { x86::dense(weight, bias, x, y, relu) };
        return;
    }
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    if kernels.uses_neon() && cols % 16 == 0 {
        // SAFETY: the target has NEON; the lengths are asserted above.
        unsafe { neon::dense(weight, bias, x, y, relu) };
        return;
    }
    let _ = kernels;
    for (r, out) in y.iter_mut().enumerate() {
        let row = &weight[r * cols..][..cols];
        let mut acc = [0f32; 8];
        let mut chunks = row.chunks_exact(8).zip(x.chunks_exact(8));
        for (w, v) in &mut chunks {
            for j in 0..8 {
                acc[j] += w[j] * v[j];
            }
        }
        let tail = cols - cols % 8;
        let mut sum: f32 = acc.iter().sum();
        for c in tail..cols {
            sum += row[c] * x[c];
        }
        let v = sum + bias[r];
        *out = if relu { v.max(0.0) } else { v };
    }
}

/// Activation values quantised at a time by [`dense_int8`] (its stack buffer, 512 bytes). It also
/// bounds each int32 sum: 256 products of an int8 weight (|q| <= 127) and an int16 activation
/// (|q| <= 32767) stay below 2^31.
pub const INT8_CHUNK: usize = 256;

/// Largest int16 activation code (symmetric: -32767..=32767).
pub const INT16_MAX_CODE: f32 = 32767.0;

/// `x / scale` rounded half away from zero to an int16 code, saturating at ±32767 (NaN to 0).
#[inline(always)]
pub fn quantize_i16(x: f32, inverse_scale: f32) -> i16 {
    let v = (x * inverse_scale).clamp(-INT16_MAX_CODE, INT16_MAX_CODE);
    (if v >= 0.0 { v + 0.5 } else { v - 0.5 }) as i16
}

/// `y = W x + b` (then `max(0, y)` with `relu`) with int8 weights: `W[r][c] = scales[r] *
/// weight[r][c]`, `weight` row-major `[y.len()][x.len()]`. The input is quantised to int16 codes
/// of step `x_scale` ([`quantize_i16`], [`INT8_CHUNK`] values at a time, on the stack), the
/// products summed exactly in int32 per chunk, and each row dequantised once. No allocation.
#[allow(clippy::too_many_arguments)]
pub fn dense_int8(
    kernels: Kernels,
    weight: &[i8],
    scales: &[f32],
    bias: &[f32],
    x: &[f32],
    x_scale: f32,
    y: &mut [f32],
    relu: bool,
) {
    let (rows, cols) = (y.len(), x.len());
    assert!(weight.len() >= size(&[rows, cols]) && scales.len() >= rows && bias.len() >= rows, "int8 dense weights");
    let inverse = 1.0 / x_scale;
    let mut codes = [0i16; INT8_CHUNK];
    y.fill(0.0);
    let mut c0 = 0;
    while c0 < cols {
        let n = INT8_CHUNK.min(cols - c0);
        for (q, &v) in codes.iter_mut().zip(&x[c0..c0 + n]) {
            *q = quantize_i16(v, inverse);
        }
        let chunk = &codes[..n];
        #[cfg(target_arch = "x86_64")]
        if kernels.avx2() && n % 16 == 0 {
            // SAFETY: AVX2 was detected; rows * cols bytes of weights were asserted above, and
            // the chunk lies within the columns.
            unsafe { x86::dense_int8_chunk(weight, cols, c0, chunk, y) };
            c0 += n;
            continue;
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        if matches!(kernels.0, Set::NeonDot) && n % 16 == 0 {
            // SAFETY: the token vouches for the dot-product instructions; rows * cols bytes of
            // weights were asserted above, and the chunk lies within the columns.
            unsafe { neon_dot::dense_int8_chunk(weight, cols, c0, chunk, y) };
            c0 += n;
            continue;
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        if kernels.uses_neon() && n % 16 == 0 {
            // SAFETY: the target has NEON; rows * cols bytes of weights were asserted above, and
            // the chunk lies within the columns.
            unsafe { neon::dense_int8_chunk(weight, cols, c0, chunk, y) };
            c0 += n;
            continue;
        }
        let _ = kernels;
        for (r, out) in y.iter_mut().enumerate() {
            let row = &weight[r * cols + c0..][..n];
            let sum: i32 = row.iter().zip(chunk).map(|(&w, &q)| w as i32 * q as i32).sum();
            *out += sum as f32;
        }
        c0 += n;
    }
    for ((out, &s), &b) in y.iter_mut().zip(scales).zip(bias) {
        let v = *out * (s * x_scale) + b;
        *out = if relu { v.max(0.0) } else { v };
    }
}

/// Largest int8 activation code of the int8 convolutions (symmetric: -127..=127; their inputs
/// are ReLU outputs, so 0..=127 in use).
pub const INT8_ACTIVATION_MAX_CODE: f32 = 127.0;

/// `x * inverse_scale` rounded to the nearest integer, halves away from zero (exactly: IEEE
/// roundTiesToAway, AArch64's `fcvtas`), saturating at ±127 (NaN to 0).
#[inline(always)]
pub fn quantize_i8(x: f32, inverse_scale: f32) -> i8 {
    libm::roundf(x * inverse_scale).clamp(-INT8_ACTIVATION_MAX_CODE, INT8_ACTIVATION_MAX_CODE) as i8
}

/// Quantises a block's input `[side][side][c]` (f32, no border) to int8 codes of step
/// `1 / inverse_scale` ([`quantize_i8`]) into `codes`, `[side + 2][side + 2][c]` with a zero
/// border: the input of [`conv_int8_relu_pool`] and [`conv0_int8_relu_pool`]. The NEON sets
/// quantise 16 values at a time (rows of `side * c % 16 == 0` values), with the same bits.
pub fn quantize_padded_i8(
    kernels: Kernels,
    input: &[f32],
    side: usize,
    c: usize,
    inverse_scale: f32,
    codes: &mut [i8],
) {
    let w = plus(side, 2);
    assert!(input.len() >= size(&[side, side, c]) && codes.len() >= size(&[w, w, c]), "int8 padded input");
    codes[..w * c].fill(0);
    codes[(w - 1) * w * c..w * w * c].fill(0);
    for y in 0..side {
        let row = &mut codes[(y + 1) * w * c..(y + 2) * w * c];
        row[..c].fill(0);
        row[(w - 1) * c..].fill(0);
        let (row, values) = (&mut row[c..(w - 1) * c], &input[y * side * c..(y + 1) * side * c]);
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        if kernels.uses_neon() && values.len() % 16 == 0 {
            // SAFETY: the target has NEON; `row` and `values` have the same length.
            unsafe { neon::quantize_i8_row(values, inverse_scale, row) };
            continue;
        }
        let _ = kernels;
        for (q, &v) in row.iter_mut().zip(values) {
            *q = quantize_i8(v, inverse_scale);
        }
    }
}

/// The operands of one int8 convolution block ([`conv_int8_relu_pool`]).
#[derive(Clone, Copy, Debug)]
pub struct Int8Block<'a> {
    pub codes: &'a [i8],
    pub side: usize,
    pub cin: usize,
    pub weight: &'a [i8],
    pub scales: &'a [f32],
    pub x_scale: f32,
    pub bias: &'a [f32],
    pub filters: usize,
}

/// Fused conv3x3 (stride 1, pad 1) + bias + ReLU + max-pool 2x2 with int8 weights and int8
/// activations, summed exactly in int32 ([`Int8Block`]'s fields):
///
/// - `codes`: `[side + 2][side + 2][cin]` int8, zero border ([`quantize_padded_i8`], step
///   `x_scale`); `cin % 4 == 0`;
/// - `weight`: `[9][cin / 4][filters][4]` int8 (tap `ky * 3 + kx`, a group of four input
///   channels, the output channel, the channel within the group: the operand order of the
///   AArch64 dot-product instructions), `w ≈ scales[o] * q`; `bias`: `[filters]` f32;
/// - `out`: `[side/2][side/2][filters]` f32.
///
/// Each pooled value is `max(0, max(window sums) * (scales[o] * x_scale) + bias[o])` (the scale
/// is above 0, so the max commutes with it). Every kernel set gives the same bits.
pub fn conv_int8_relu_pool(kernels: Kernels, block: Int8Block, out: &mut [f32]) {
    let Int8Block { codes, side, cin, weight, scales, bias, filters, .. } = block;
    let os = pooled(side);
    assert!(cin % 4 == 0, "int8 convolutions take groups of four input channels");
    assert!(codes.len() >= size(&[plus(side, 2), side + 2, cin]), "int8 convolution input buffer");
    let weights = size(&[9, cin, filters]);
    assert!(weight.len() >= weights && scales.len() >= filters && bias.len() >= filters, "int8 weights");
    assert!(out.len() >= size(&[os, os, filters]), "int8 convolution output buffer");
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    if matches!(kernels.0, Set::NeonDot) && filters % 16 == 0 && cin % 16 == 0 {
        // SAFETY: the token vouches for the dot-product instructions (`neon_dot_unchecked`);
        // every access is within the lengths asserted above.
        unsafe { neon_dot::conv_int8_relu_pool(block, out) };
        return;
    }
    let _ = kernels;
    conv_int8_portable(block, out);
}

fn conv_int8_portable(block: Int8Block, out: &mut [f32]) {
    let Int8Block { codes, side, cin, weight, scales, x_scale, bias, filters } = block;
    const LANES: usize = 16;
    let (os, iw, groups) = (pooled(side), side + 2, cin / 4);
    for py in 0..os {
        for px in 0..os {
            let mut cb = 0;
            while cb < filters {
                let width = LANES.min(filters - cb);
                let mut acc = [[0i32; LANES]; 4];
                for t in 0..9 {
                    let (ky, kx) = (t / 3, t % 3);
                    for (d, a) in acc.iter_mut().enumerate() {
                        let (y, x) = (2 * py + d / 2 + ky, 2 * px + d % 2 + kx);
                        let pixel = &codes[(y * iw + x) * cin..][..cin];
                        for g in 0..groups {
                            let w = &weight[((t * groups + g) * filters + cb) * 4..][..width * 4];
                            let p = &pixel[4 * g..4 * g + 4];
                            for j in 0..width {
                                let w = &w[4 * j..4 * j + 4];
                                a[j] += (0..4).map(|k| w[k] as i32 * p[k] as i32).sum::<i32>();
                            }
                        }
                    }
                }
                let o = &mut out[(py * os + px) * filters + cb..][..width];
                for j in 0..width {
                    let m = acc[0][j].max(acc[1][j]).max(acc[2][j]).max(acc[3][j]);
                    o[j] = (m as f32 * (scales[cb + j] * x_scale) + bias[cb + j]).max(0.0);
                }
                cb += width;
            }
        }
    }
}

/// Block 0's fused conv3x3 (stride 1, pad 1) + bias + ReLU + max-pool 2x2 with int8 weights and
/// activations, one input channel ([`Int8Block`] with `cin == 1`):
///
/// - `codes`: `[side + 2][side + 2]` int8, zero border ([`quantize_padded_i8`] of the view,
///   step `x_scale`), then at least [`super::format::VIEW_CODE_SLACK`] more bytes (any value);
/// - `weight`: `[3][filters][4]` int8: kernel row `ky`, the output channel, then `kx` 0..=2 and
///   a fourth code multiplied by the code right of the row's three (0 in a checked file, which
///   makes the product 0); `w ≈ scales[o] * q`; `bias`: `[filters]` f32;
/// - `out`: `[side/2][side/2][filters]` f32.
///
/// Each kernel row's four codes are one group of a dot product, so the dot-product kernel takes
/// three `sdot`s a window position and 4 output channels. The pooled values are as
/// [`conv_int8_relu_pool`]'s; every kernel set gives the same bits.
pub fn conv0_int8_relu_pool(kernels: Kernels, block: Int8Block, out: &mut [f32]) {
    let Int8Block { codes, side, cin, weight, scales, bias, filters, .. } = block;
    let os = pooled(side);
    assert!(cin == 1, "block 0 takes one input channel");
    let view = plus(size(&[plus(side, 2), side + 2]), super::format::VIEW_CODE_SLACK);
    assert!(codes.len() >= view, "int8 view codes");
    let weights = size(&[12, filters]);
    assert!(weight.len() >= weights && scales.len() >= filters && bias.len() >= filters, "int8 weights");
    assert!(out.len() >= size(&[os, os, filters]), "int8 convolution output buffer");
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    if matches!(kernels.0, Set::NeonDot) && filters % 16 == 0 {
        // SAFETY: the token vouches for the dot-product instructions (`neon_dot_unchecked`);
        // every access is within the lengths asserted above.
        unsafe { neon_dot::conv0_int8_relu_pool(block, out) };
        return;
    }
    let _ = kernels;
    let Int8Block { x_scale, .. } = block;
    let iw = side + 2;
    for py in 0..os {
        for px in 0..os {
            for o in 0..filters {
                let mut best = i32::MIN;
                for d in 0..4 {
                    let at = (2 * py + d / 2) * iw + 2 * px + d % 2;
                    let mut sum = 0i32;
                    for ky in 0..3 {
                        let (w, c) = (&weight[(ky * filters + o) * 4..][..4], &codes[at + ky * iw..][..4]);
                        sum += (0..4).map(|k| w[k] as i32 * c[k] as i32).sum::<i32>();
                    }
                    best = best.max(sum);
                }
                out[(py * os + px) * filters + o] = (best as f32 * (scales[o] * x_scale) + bias[o]).max(0.0);
            }
        }
    }
}

/// `e^x` to about 2 ulp over the f32 range (Cephes' polynomial), branch-free so that it
/// vectorizes; inputs are clamped to `[-87.3, 88.3]`.
#[inline(always)]
// Cephes' coefficients, as published.
#[allow(clippy::excessive_precision)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = core::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to an integer.
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 5.000_000_1e-1;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 * sigmoid(2.0 * x) - 1.0
}

#[inline(always)]
fn gru_body(gi: &[f32], gh: &[f32], state: &mut [f32]) {
    let h = state.len();
    let (ir, rest) = gi.split_at(h);
    let (iz, inn) = rest.split_at(h);
    let (hr, rest) = gh.split_at(h);
    let (hz, hn) = rest.split_at(h);
    for k in 0..h {
        let r = sigmoid(ir[k] + hr[k]);
        let z = sigmoid(iz[k] + hz[k]);
        let n = tanh(inn[k] + r * hn[k]);
        state[k] = n + z * (state[k] - n);
    }
}

/// The GRU cell's update from both projections `gi = W_i x + b_i`, `gh = W_h h + b_h`
/// (`[3H]` each, gates r, z, n): `r = σ(gi_r + gh_r)`, `z = σ(gi_z + gh_z)`,
/// `n = tanh(gi_n + r * gh_n)`, `h' = n + z (h - n)`, written over `state` `[H]`.
pub fn gru_update(kernels: Kernels, gi: &[f32], gh: &[f32], state: &mut [f32]) {
    let h = state.len();
    assert!(gi.len() >= size(&[3, h]) && gh.len() >= 3 * h, "GRU gate buffers");
    let (gi, gh) = (&gi[..3 * h], &gh[..3 * h]);
    #[cfg(target_arch = "x86_64")]
    if kernels.avx2() {
        // SAFETY: the token vouches for AVX2 and FMA (detected, or promised by the caller of
        // `avx2_fma_unchecked`); the body is safe code.
        unsafe { x86::gru(gi, gh, state) };
        return;
    }
    // On AArch64 the portable body is already compiled for NEON (part of the target), so the
    // NEON sets run it as it is.
    let _ = kernels;
    gru_body(gi, gh, state);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::*;

    /// AVX2 and FMA in the CPU, and the AVX state enabled by the OS (`XCR0` bits 1 and 2).
    pub fn avx2_fma_supported() -> bool {
        // SAFETY: `cpuid` exists on every x86-64 CPU; `xgetbv` is only run when OSXSAVE says the
        // OS enabled it.
        unsafe {
            let leaf1 = __cpuid(1);
            let (fma, osxsave, avx) =
                (leaf1.ecx & (1 << 12) != 0, leaf1.ecx & (1 << 27) != 0, leaf1.ecx & (1 << 28) != 0);
            if !(fma && osxsave && avx) {
                return false;
            }
            if xcr0() & 0b110 != 0b110 {
                return false;
            }
            if __cpuid(0).eax < 7 {
                return false;
            }
            __cpuid_count(7, 0).ebx & (1 << 5) != 0
        }
    }

    #[target_feature(enable = "xsave")]
    unsafe fn xcr0() -> u64 {
        _xgetbv(0)
    }

    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// See [`super::conv3x3_full`]; `filters % 16 == 0`. Per pixel and 16 output channels, two
    /// accumulators started at the bias.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn conv3x3_full(
        input: &[f32],
        side: usize,
        cin: usize,
        weight: &[f32],
        bias: &[f32],
        filters: usize,
        out: &mut [f32],
    ) {
        let iw = side + 2;
        let (inp, wp, bp, op) = (input.as_ptr(), weight.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        for y in 0..side {
            for x in 0..side {
                let mut cb = 0;
                while cb < filters {
                    let (mut a, mut b) = (_mm256_loadu_ps(bp.add(cb)), _mm256_loadu_ps(bp.add(cb + 8)));
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let p = inp.add(((y + ky) * iw + x + kx) * cin);
                            let taps = wp.add((ky * 3 + kx) * cin * filters + cb);
                            for ci in 0..cin {
                                let v = _mm256_broadcast_ss(&*p.add(ci));
                                a = _mm256_fmadd_ps(v, _mm256_loadu_ps(taps.add(ci * filters)), a);
                                b = _mm256_fmadd_ps(v, _mm256_loadu_ps(taps.add(ci * filters + 8)), b);
                            }
                        }
                    }
                    let o = op.add((y * side + x) * filters + cb);
                    _mm256_storeu_ps(o, a);
                    _mm256_storeu_ps(o.add(8), b);
                    cb += 16;
                }
            }
        }
    }

    /// See [`super::conv_relu_pool`]; `filters % 16 == 0`. Per pooled pixel and 16 output
    /// channels: the four window positions times two vectors of 8 channels, 8 accumulators.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn conv_relu_pool(
        input: &[f32],
        side: usize,
        cin: usize,
        weight: &[f32],
        bias: &[f32],
        filters: usize,
        out: &mut [f32],
        pad: usize,
    ) {
        let (os, iw) = (side / 2, side + 2);
        let ow = os + 2 * pad;
        let (inp, wp, bp, op) = (input.as_ptr(), weight.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let zero = _mm256_setzero_ps();
        for py in 0..os {
            for px in 0..os {
                let mut cb = 0;
                while cb < filters {
                    let (mut a0, mut a1, mut a2, mut a3) = (zero, zero, zero, zero);
                    let (mut b0, mut b1, mut b2, mut b3) = (zero, zero, zero, zero);
                    for ky in 0..3 {
                        let row0 = inp.add(((2 * py + ky) * iw + 2 * px) * cin);
                        let row1 = row0.add(iw * cin);
                        for kx in 0..3 {
                            let (p0, p1) = (row0.add(kx * cin), row0.add((kx + 1) * cin));
                            let (p2, p3) = (row1.add(kx * cin), row1.add((kx + 1) * cin));
                            let taps = wp.add((ky * 3 + kx) * cin * filters + cb);
                            for ci in 0..cin {
                                let w0 = _mm256_loadu_ps(taps.add(ci * filters));
                                let w1 = _mm256_loadu_ps(taps.add(ci * filters + 8));
                                let x0 = _mm256_broadcast_ss(&*p0.add(ci));
                                let x1 = _mm256_broadcast_ss(&*p1.add(ci));
                                let x2 = _mm256_broadcast_ss(&*p2.add(ci));
                                let x3 = _mm256_broadcast_ss(&*p3.add(ci));
                                a0 = _mm256_fmadd_ps(x0, w0, a0);
                                b0 = _mm256_fmadd_ps(x0, w1, b0);
                                a1 = _mm256_fmadd_ps(x1, w0, a1);
                                b1 = _mm256_fmadd_ps(x1, w1, b1);
                                a2 = _mm256_fmadd_ps(x2, w0, a2);
                                b2 = _mm256_fmadd_ps(x2, w1, b2);
                                a3 = _mm256_fmadd_ps(x3, w0, a3);
                                b3 = _mm256_fmadd_ps(x3, w1, b3);
                            }
                        }
                    }
                    let a = _mm256_max_ps(_mm256_max_ps(a0, a1), _mm256_max_ps(a2, a3));
                    let b = _mm256_max_ps(_mm256_max_ps(b0, b1), _mm256_max_ps(b2, b3));
                    let a = _mm256_max_ps(_mm256_add_ps(a, _mm256_loadu_ps(bp.add(cb))), zero);
                    let b = _mm256_max_ps(_mm256_add_ps(b, _mm256_loadu_ps(bp.add(cb + 8))), zero);
                    let o = op.add(((py + pad) * ow + px + pad) * filters + cb);
                    _mm256_storeu_ps(o, a);
                    _mm256_storeu_ps(o.add(8), b);
                    cb += 16;
                }
            }
        }
    }

    /// See [`super::winograd`] (`MODE` one of its outputs, `skip` read only for
    /// `SKIP_POOL`); `cin % 8 == 0`, `filters % 16 == 0`. Transforms run on 8 channels at a
    /// time; the products on 4 tiles times 16 output channels (8 accumulators).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn winograd<const MODE: u8>(
        input: &[f32],
        side: usize,
        cin: usize,
        u: &[f32],
        bias: &[f32],
        filters: usize,
        out: &mut [f32],
        skip: &[f32],
        scratch: &mut [f32],
    ) {
        const T: usize = super::TILES;
        let os = side / 2;
        let tiles = os * os;
        let (inp, up, bp, op) = (input.as_ptr(), u.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let v = scratch.as_mut_ptr();
        let m = v.add(16 * T * cin);
        let zero = _mm256_setzero_ps();
        let mut t0 = 0;
        while t0 < tiles {
            let nt = T.min(tiles - t0);
            // V = Bᵀ d B, 8 channels at a time.
            for t in 0..T {
                let (py, px) = ((t0 + t) / os, (t0 + t) % os);
                let mut c = 0;
                while c < cin {
                    let mut d = [zero; 16];
                    if t < nt {
                        for r in 0..4 {
                            let y = (2 * py + r).wrapping_sub(1);
                            if y >= side {
                                continue;
                            }
                            for col in 0..4 {
                                let x = (2 * px + col).wrapping_sub(1);
                                if x < side {
                                    let v = _mm256_loadu_ps(inp.add((y * side + x) * cin + c));
                                    d[4 * r + col] = if MODE == super::SKIP_POOL { _mm256_max_ps(v, zero) } else { v };
                                }
                            }
                        }
                    }
                    let mut tt = [zero; 16];
                    for k in 0..4 {
                        tt[k] = _mm256_sub_ps(d[k], d[8 + k]);
                        tt[4 + k] = _mm256_add_ps(d[4 + k], d[8 + k]);
                        tt[8 + k] = _mm256_sub_ps(d[8 + k], d[4 + k]);
                        tt[12 + k] = _mm256_sub_ps(d[4 + k], d[12 + k]);
                    }
                    for r in 0..4 {
                        let row = [tt[4 * r], tt[4 * r + 1], tt[4 * r + 2], tt[4 * r + 3]];
                        let vals = [
                            _mm256_sub_ps(row[0], row[2]),
                            _mm256_add_ps(row[1], row[2]),
                            _mm256_sub_ps(row[2], row[1]),
                            _mm256_sub_ps(row[1], row[3]),
                        ];
                        for (k, value) in vals.iter().enumerate() {
                            _mm256_storeu_ps(v.add(((4 * r + k) * T + t) * cin + c), *value);
                        }
                    }
                    c += 8;
                }
            }
            // M = Σ_c U ⊙ V: per position, 4 tiles x 16 output channels.
            for xi in 0..16 {
                let vx = v.add(xi * T * cin);
                let ux = up.add(xi * cin * filters);
                let mut cb = 0;
                while cb < filters {
                    let (mut a0, mut a1, mut a2, mut a3) = (zero, zero, zero, zero);
                    let (mut b0, mut b1, mut b2, mut b3) = (zero, zero, zero, zero);
                    for c in 0..cin {
                        let w0 = _mm256_loadu_ps(ux.add(c * filters + cb));
                        let w1 = _mm256_loadu_ps(ux.add(c * filters + cb + 8));
                        let x0 = _mm256_broadcast_ss(&*vx.add(c));
                        let x1 = _mm256_broadcast_ss(&*vx.add(cin + c));
                        let x2 = _mm256_broadcast_ss(&*vx.add(2 * cin + c));
                        let x3 = _mm256_broadcast_ss(&*vx.add(3 * cin + c));
                        a0 = _mm256_fmadd_ps(x0, w0, a0);
                        b0 = _mm256_fmadd_ps(x0, w1, b0);
                        a1 = _mm256_fmadd_ps(x1, w0, a1);
                        b1 = _mm256_fmadd_ps(x1, w1, b1);
                        a2 = _mm256_fmadd_ps(x2, w0, a2);
                        b2 = _mm256_fmadd_ps(x2, w1, b2);
                        a3 = _mm256_fmadd_ps(x3, w0, a3);
                        b3 = _mm256_fmadd_ps(x3, w1, b3);
                    }
                    let mx = m.add(xi * T * filters + cb);
                    for (t, (a, b)) in [(a0, b0), (a1, b1), (a2, b2), (a3, b3)].iter().enumerate() {
                        _mm256_storeu_ps(mx.add(t * filters), *a);
                        _mm256_storeu_ps(mx.add(t * filters + 8), *b);
                    }
                    cb += 16;
                }
            }
            // Y = Aᵀ M A, pooled, biased, rectified (or as MODE says); 8 output channels at a
            // time.
            for t in 0..nt {
                let (py, px) = ((t0 + t) / os, (t0 + t) % os);
                let mut c = 0;
                while c < filters {
                    let at = |xi: usize| _mm256_loadu_ps(m.add((xi * T + t) * filters + c));
                    let mut s0 = [zero; 4];
                    let mut s1 = [zero; 4];
                    for j in 0..4 {
                        let (r0, r1, r2, r3) = (at(j), at(4 + j), at(8 + j), at(12 + j));
                        s0[j] = _mm256_add_ps(_mm256_add_ps(r0, r1), r2);
                        s1[j] = _mm256_sub_ps(_mm256_sub_ps(r1, r2), r3);
                    }
                    let y00 = _mm256_add_ps(_mm256_add_ps(s0[0], s0[1]), s0[2]);
                    let y01 = _mm256_sub_ps(_mm256_sub_ps(s0[1], s0[2]), s0[3]);
                    let y10 = _mm256_add_ps(_mm256_add_ps(s1[0], s1[1]), s1[2]);
                    let y11 = _mm256_sub_ps(_mm256_sub_ps(s1[1], s1[2]), s1[3]);
                    let b = _mm256_loadu_ps(bp.add(c));
                    if MODE == super::POOL {
                        let y = _mm256_max_ps(_mm256_max_ps(y00, y01), _mm256_max_ps(y10, y11));
                        let y = _mm256_max_ps(_mm256_add_ps(y, b), zero);
                        _mm256_storeu_ps(op.add((t0 + t) * filters + c), y);
                    } else {
                        let at = super::tile_offsets(side, filters, py, px, c);
                        let ys = [y00, y01, y10, y11];
                        if MODE == super::FULL {
                            for (&i, y) in at.iter().zip(ys) {
                                _mm256_storeu_ps(op.add(i), _mm256_add_ps(y, b));
                            }
                        } else {
                            let sp = skip.as_ptr();
                            let z0 = _mm256_add_ps(ys[0], _mm256_loadu_ps(sp.add(at[0])));
                            let z1 = _mm256_add_ps(ys[1], _mm256_loadu_ps(sp.add(at[1])));
                            let z2 = _mm256_add_ps(ys[2], _mm256_loadu_ps(sp.add(at[2])));
                            let z3 = _mm256_add_ps(ys[3], _mm256_loadu_ps(sp.add(at[3])));
                            let y = _mm256_max_ps(_mm256_max_ps(z0, z1), _mm256_max_ps(z2, z3));
                            _mm256_storeu_ps(op.add((t0 + t) * filters + c), _mm256_max_ps(_mm256_add_ps(y, b), zero));
                        }
                    }
                    c += 8;
                }
            }
            t0 += T;
        }
    }

    /// See [`super::dense`]; `x.len() % 16 == 0`. Four rows at a time, two accumulators each.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dense(weight: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
        let (rows, cols) = (y.len(), x.len());
        let (wp, xp) = (weight.as_ptr(), x.as_ptr());
        let finish = |v: f32, r: usize| {
            let v = v + bias[r];
            if relu {
                v.max(0.0)
            } else {
                v
            }
        };
        let mut r = 0;
        while r + 4 <= rows {
            let zero = _mm256_setzero_ps();
            let mut acc = [zero; 8];
            let w = [wp.add(r * cols), wp.add((r + 1) * cols), wp.add((r + 2) * cols), wp.add((r + 3) * cols)];
            let mut c = 0;
            while c < cols {
                let x0 = _mm256_loadu_ps(xp.add(c));
                let x1 = _mm256_loadu_ps(xp.add(c + 8));
                acc[0] = _mm256_fmadd_ps(_mm256_loadu_ps(w[0].add(c)), x0, acc[0]);
                acc[1] = _mm256_fmadd_ps(_mm256_loadu_ps(w[0].add(c + 8)), x1, acc[1]);
                acc[2] = _mm256_fmadd_ps(_mm256_loadu_ps(w[1].add(c)), x0, acc[2]);
                acc[3] = _mm256_fmadd_ps(_mm256_loadu_ps(w[1].add(c + 8)), x1, acc[3]);
                acc[4] = _mm256_fmadd_ps(_mm256_loadu_ps(w[2].add(c)), x0, acc[4]);
                acc[5] = _mm256_fmadd_ps(_mm256_loadu_ps(w[2].add(c + 8)), x1, acc[5]);
                acc[6] = _mm256_fmadd_ps(_mm256_loadu_ps(w[3].add(c)), x0, acc[6]);
                acc[7] = _mm256_fmadd_ps(_mm256_loadu_ps(w[3].add(c + 8)), x1, acc[7]);
                c += 16;
            }
            for k in 0..4 {
                y[r + k] = finish(hsum(_mm256_add_ps(acc[2 * k], acc[2 * k + 1])), r + k);
            }
            r += 4;
        }
        while r < rows {
            let w = wp.add(r * cols);
            let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            let mut c = 0;
            while c < cols {
                a0 = _mm256_fmadd_ps(_mm256_loadu_ps(w.add(c)), _mm256_loadu_ps(xp.add(c)), a0);
                a1 = _mm256_fmadd_ps(_mm256_loadu_ps(w.add(c + 8)), _mm256_loadu_ps(xp.add(c + 8)), a1);
                c += 16;
            }
            y[r] = finish(hsum(_mm256_add_ps(a0, a1)), r);
            r += 1;
        }
    }

    #[inline(always)]
    unsafe fn hsum_epi32(v: __m256i) -> i32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b01_00_11_10));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
        _mm_cvtsi128_si32(s)
    }

    /// One chunk of [`super::dense_int8`]: `y[r] += Σ_j weight[r][c0 + j] * codes[j]`, exact in
    /// int32; `codes.len() % 16 == 0`, `weight` holds `y.len() * cols` bytes. Four rows at a time:
    /// 16 weights widened to int16, multiplied and pair-summed into 8 int32 lanes (`vpmaddwd`).
    #[target_feature(enable = "avx2")]
    pub unsafe fn dense_int8_chunk(weight: &[i8], cols: usize, c0: usize, codes: &[i16], y: &mut [f32]) {
        let (rows, n) = (y.len(), codes.len());
        let (wp, qp) = (weight.as_ptr(), codes.as_ptr());
        let row = |r: usize, c: usize| _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.add(r * cols + c0 + c).cast()));
        let mut r = 0;
        while r + 4 <= rows {
            let mut acc = [_mm256_setzero_si256(); 4];
            let mut c = 0;
            while c < n {
                let x = _mm256_loadu_si256(qp.add(c).cast());
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_add_epi32(*a, _mm256_madd_epi16(row(r + k, c), x));
                }
                c += 16;
            }
            for (k, a) in acc.iter().enumerate() {
                y[r + k] += hsum_epi32(*a) as f32;
            }
            r += 4;
        }
        while r < rows {
            let mut a = _mm256_setzero_si256();
            let mut c = 0;
            while c < n {
                a = _mm256_add_epi32(a, _mm256_madd_epi16(row(r, c), _mm256_loadu_si256(qp.add(c).cast())));
                c += 16;
            }
            y[r] += hsum_epi32(a) as f32;
            r += 1;
        }
    }

    /// [`super::gru_update`]'s body compiled for AVX2 + FMA (the compiler vectorizes it).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gru(gi: &[f32], gh: &[f32], state: &mut [f32]) {
        super::gru_body(gi, gh, state)
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod neon {
    //! The NEON forms of the AVX2 kernels: 4 lanes a vector instead of 8, 32 registers instead of
    //! 16, so each keeps as many values in flight with twice the accumulators.
    use core::arch::aarch64::*;

    /// See [`super::conv_relu_pool`]; `filters % 16 == 0`. Per pooled pixel and 16 output
    /// channels: the four window positions times four vectors of 4 channels, 16 accumulators.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn conv_relu_pool(
        input: &[f32],
        side: usize,
        cin: usize,
        weight: &[f32],
        bias: &[f32],
        filters: usize,
        out: &mut [f32],
        pad: usize,
    ) {
        let (os, iw) = (side / 2, side + 2);
        let ow = os + 2 * pad;
        let (inp, wp, bp, op) = (input.as_ptr(), weight.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let zero = vdupq_n_f32(0.0);
        for py in 0..os {
            for px in 0..os {
                let mut cb = 0;
                while cb < filters {
                    // acc[d][j]: window position d (row-major in the 2x2), channels cb + 4j...
                    let mut acc = [[zero; 4]; 4];
                    for ky in 0..3 {
                        let row0 = inp.add(((2 * py + ky) * iw + 2 * px) * cin);
                        let row1 = row0.add(iw * cin);
                        for kx in 0..3 {
                            let p = [
                                row0.add(kx * cin),
                                row0.add((kx + 1) * cin),
                                row1.add(kx * cin),
                                row1.add((kx + 1) * cin),
                            ];
                            let taps = wp.add((ky * 3 + kx) * cin * filters + cb);
                            for ci in 0..cin {
                                let t = taps.add(ci * filters);
                                let w = [vld1q_f32(t), vld1q_f32(t.add(4)), vld1q_f32(t.add(8)), vld1q_f32(t.add(12))];
                                for (a, pd) in acc.iter_mut().zip(p) {
                                    let x = *pd.add(ci);
                                    for (aj, wj) in a.iter_mut().zip(w) {
                                        *aj = vfmaq_n_f32(*aj, wj, x);
                                    }
                                }
                            }
                        }
                    }
                    let o = op.add(((py + pad) * ow + px + pad) * filters + cb);
                    for j in 0..4 {
                        let m = vmaxq_f32(vmaxq_f32(acc[0][j], acc[1][j]), vmaxq_f32(acc[2][j], acc[3][j]));
                        let m = vmaxq_f32(vaddq_f32(m, vld1q_f32(bp.add(cb + 4 * j))), zero);
                        vst1q_f32(o.add(4 * j), m);
                    }
                    cb += 16;
                }
            }
        }
    }

    /// See [`super::winograd`] ([`super::WinogradOut::ReluPool`]); `cin % 4 == 0`, `filters % 16 == 0`. Transforms run
    /// on 4 channels at a time; the products on 4 tiles times 16 output channels (16
    /// accumulators).
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn winograd_relu_pool(
        input: &[f32],
        side: usize,
        cin: usize,
        u: &[f32],
        bias: &[f32],
        filters: usize,
        out: &mut [f32],
        scratch: &mut [f32],
    ) {
        const T: usize = super::TILES;
        let os = side / 2;
        let tiles = os * os;
        let (inp, up, bp, op) = (input.as_ptr(), u.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let v = scratch.as_mut_ptr();
        let m = v.add(16 * T * cin);
        let zero = vdupq_n_f32(0.0);
        let mut t0 = 0;
        while t0 < tiles {
            let nt = T.min(tiles - t0);
            // V = Bᵀ d B, 4 channels at a time.
            for t in 0..T {
                let (py, px) = ((t0 + t) / os, (t0 + t) % os);
                let mut c = 0;
                while c < cin {
                    let mut d = [zero; 16];
                    if t < nt {
                        for r in 0..4 {
                            let y = (2 * py + r).wrapping_sub(1);
                            if y >= side {
                                continue;
                            }
                            for col in 0..4 {
                                let x = (2 * px + col).wrapping_sub(1);
                                if x < side {
                                    d[4 * r + col] = vld1q_f32(inp.add((y * side + x) * cin + c));
                                }
                            }
                        }
                    }
                    let mut tt = [zero; 16];
                    for k in 0..4 {
                        tt[k] = vsubq_f32(d[k], d[8 + k]);
                        tt[4 + k] = vaddq_f32(d[4 + k], d[8 + k]);
                        tt[8 + k] = vsubq_f32(d[8 + k], d[4 + k]);
                        tt[12 + k] = vsubq_f32(d[4 + k], d[12 + k]);
                    }
                    for r in 0..4 {
                        let row = [tt[4 * r], tt[4 * r + 1], tt[4 * r + 2], tt[4 * r + 3]];
                        let vals = [
                            vsubq_f32(row[0], row[2]),
                            vaddq_f32(row[1], row[2]),
                            vsubq_f32(row[2], row[1]),
                            vsubq_f32(row[1], row[3]),
                        ];
                        for (k, value) in vals.iter().enumerate() {
                            vst1q_f32(v.add(((4 * r + k) * T + t) * cin + c), *value);
                        }
                    }
                    c += 4;
                }
            }
            // M = Σ_c U ⊙ V: per position, 4 tiles x 16 output channels.
            for xi in 0..16 {
                let vx = v.add(xi * T * cin);
                let ux = up.add(xi * cin * filters);
                let mut cb = 0;
                while cb < filters {
                    let mut acc = [[zero; 4]; T];
                    for c in 0..cin {
                        let w = ux.add(c * filters + cb);
                        let w = [vld1q_f32(w), vld1q_f32(w.add(4)), vld1q_f32(w.add(8)), vld1q_f32(w.add(12))];
                        for (t, a) in acc.iter_mut().enumerate() {
                            let x = *vx.add(t * cin + c);
                            for (aj, wj) in a.iter_mut().zip(w) {
                                *aj = vfmaq_n_f32(*aj, wj, x);
                            }
                        }
                    }
                    let mx = m.add(xi * T * filters + cb);
                    for (t, a) in acc.iter().enumerate() {
                        for (j, aj) in a.iter().enumerate() {
                            vst1q_f32(mx.add(t * filters + 4 * j), *aj);
                        }
                    }
                    cb += 16;
                }
            }
            // Y = Aᵀ M A, pooled, biased, rectified; 4 output channels at a time.
            for t in 0..nt {
                let mut c = 0;
                while c < filters {
                    let at = |xi: usize| vld1q_f32(m.add((xi * T + t) * filters + c));
                    let mut s0 = [zero; 4];
                    let mut s1 = [zero; 4];
                    for j in 0..4 {
                        let (r0, r1, r2, r3) = (at(j), at(4 + j), at(8 + j), at(12 + j));
                        s0[j] = vaddq_f32(vaddq_f32(r0, r1), r2);
                        s1[j] = vsubq_f32(vsubq_f32(r1, r2), r3);
                    }
                    let y00 = vaddq_f32(vaddq_f32(s0[0], s0[1]), s0[2]);
                    let y01 = vsubq_f32(vsubq_f32(s0[1], s0[2]), s0[3]);
                    let y10 = vaddq_f32(vaddq_f32(s1[0], s1[1]), s1[2]);
                    let y11 = vsubq_f32(vsubq_f32(s1[1], s1[2]), s1[3]);
                    let y = vmaxq_f32(vmaxq_f32(y00, y01), vmaxq_f32(y10, y11));
                    let y = vmaxq_f32(vaddq_f32(y, vld1q_f32(bp.add(c))), zero);
                    vst1q_f32(op.add((t0 + t) * filters + c), y);
                    c += 4;
                }
            }
            t0 += T;
        }
    }

    /// See [`super::dense`]; `x.len() % 16 == 0`. Four rows at a time, four accumulators each.
    pub unsafe fn dense(weight: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
        let (rows, cols) = (y.len(), x.len());
        let (wp, xp) = (weight.as_ptr(), x.as_ptr());
        let finish = |v: f32, r: usize| {
            let v = v + bias[r];
            if relu {
                v.max(0.0)
            } else {
                v
            }
        };
        let sum = |a: [float32x4_t; 4]| vaddvq_f32(vaddq_f32(vaddq_f32(a[0], a[1]), vaddq_f32(a[2], a[3])));
        let zero = vdupq_n_f32(0.0);
        let mut r = 0;
        while r + 4 <= rows {
            let mut acc = [[zero; 4]; 4];
            let w = [wp.add(r * cols), wp.add((r + 1) * cols), wp.add((r + 2) * cols), wp.add((r + 3) * cols)];
            let mut c = 0;
            while c < cols {
                let xv = [
                    vld1q_f32(xp.add(c)),
                    vld1q_f32(xp.add(c + 4)),
                    vld1q_f32(xp.add(c + 8)),
                    vld1q_f32(xp.add(c + 12)),
                ];
                for (a, wk) in acc.iter_mut().zip(w) {
                    for (j, (aj, xj)) in a.iter_mut().zip(xv).enumerate() {
                        *aj = vfmaq_f32(*aj, vld1q_f32(wk.add(c + 4 * j)), xj);
                    }
                }
                c += 16;
            }
            for (k, a) in acc.iter().enumerate() {
                y[r + k] = finish(sum(*a), r + k);
            }
            r += 4;
        }
        while r < rows {
            let w = wp.add(r * cols);
            let mut a = [zero; 4];
            let mut c = 0;
            while c < cols {
                for (j, aj) in a.iter_mut().enumerate() {
                    *aj = vfmaq_f32(*aj, vld1q_f32(w.add(c + 4 * j)), vld1q_f32(xp.add(c + 4 * j)));
                }
                c += 16;
            }
            y[r] = finish(sum(a), r);
            r += 1;
        }
    }

    /// [`super::quantize_i8`] of 16 values at a time, with the same codes: `fcvtas` rounds halves
    /// away from zero (and NaN to 0) as `roundf` does, and the saturating narrowings (`sqxtn`)
    /// then `smax` clamp to -127..=127 as the float clamp does; `values.len() % 16 == 0`,
    /// `codes` as long.
    pub unsafe fn quantize_i8_row(values: &[f32], inverse_scale: f32, codes: &mut [i8]) {
        let (inv, low) = (vdupq_n_f32(inverse_scale), vdupq_n_s8(-(super::INT8_ACTIVATION_MAX_CODE as i8)));
        let code = |p: *const f32| vcvtaq_s32_f32(vmulq_f32(vld1q_f32(p), inv));
        let (vp, cp) = (values.as_ptr(), codes.as_mut_ptr());
        let mut i = 0;
        while i < values.len() {
            let a = vqmovn_high_s32(vqmovn_s32(code(vp.add(i))), code(vp.add(i + 4)));
            let b = vqmovn_high_s32(vqmovn_s32(code(vp.add(i + 8))), code(vp.add(i + 12)));
            vst1q_s8(cp.add(i), vmaxq_s8(vqmovn_high_s16(vqmovn_s16(a), b), low));
            i += 16;
        }
    }

    /// One chunk of [`super::dense_int8`]: `y[r] += Σ_j weight[r][c0 + j] * codes[j]`, exact in
    /// int32; `codes.len() % 16 == 0`, `weight` holds `y.len() * cols` bytes. Four rows at a time:
    /// 16 weights widened to int16 (`sxtl`), multiplied by the int16 codes and accumulated into
    /// int32 lanes (`smlal`, `smlal2`).
    pub unsafe fn dense_int8_chunk(weight: &[i8], cols: usize, c0: usize, codes: &[i16], y: &mut [f32]) {
        let (rows, n) = (y.len(), codes.len());
        let (wp, qp) = (weight.as_ptr(), codes.as_ptr());
        let zero = vdupq_n_s32(0);
        // acc[0..2] take columns c..c+8, acc[2..4] columns c+8..c+16 (the low and high halves).
        let step = |acc: &mut [int32x4_t; 4], w: *const i8, q: [int16x8_t; 2]| {
            let w = vld1q_s8(w);
            let (lo, hi) = (vmovl_s8(vget_low_s8(w)), vmovl_high_s8(w));
            acc[0] = vmlal_s16(acc[0], vget_low_s16(lo), vget_low_s16(q[0]));
            acc[1] = vmlal_high_s16(acc[1], lo, q[0]);
            acc[2] = vmlal_s16(acc[2], vget_low_s16(hi), vget_low_s16(q[1]));
            acc[3] = vmlal_high_s16(acc[3], hi, q[1]);
        };
        let sum = |a: [int32x4_t; 4]| vaddvq_s32(vaddq_s32(vaddq_s32(a[0], a[1]), vaddq_s32(a[2], a[3])));
        let mut r = 0;
        while r + 4 <= rows {
            let mut acc = [[zero; 4]; 4];
            let mut c = 0;
            while c < n {
                let q = [vld1q_s16(qp.add(c)), vld1q_s16(qp.add(c + 8))];
                for (k, a) in acc.iter_mut().enumerate() {
                    step(a, wp.add((r + k) * cols + c0 + c), q);
                }
                c += 16;
            }
            for (k, a) in acc.iter().enumerate() {
                y[r + k] += sum(*a) as f32;
            }
            r += 4;
        }
        while r < rows {
            let mut a = [zero; 4];
            let mut c = 0;
            while c < n {
                step(&mut a, wp.add(r * cols + c0 + c), [vld1q_s16(qp.add(c)), vld1q_s16(qp.add(c + 8))]);
                c += 16;
            }
            y[r] += sum(a) as f32;
            r += 1;
        }
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod neon_dot {
    //! The kernels that use the dot-product instructions (FEAT_DotProd), written as inline
    //! assembly: their intrinsics are not stable in the Rust this project builds with.
    use core::arch::aarch64::*;

    /// `acc[i] += Σ_k w[4i + k] * a[4L + k]` (`sdot` by element): four output channels' sums of
    /// a group of four input channels, the group picked from `a` by `L`.
    #[inline(always)]
    unsafe fn sdot_lane<const L: i32>(acc: int32x4_t, w: int8x16_t, a: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        core::arch::asm!(
            ".arch_extension dotprod",
            "sdot {acc:v}.4s, {w:v}.16b, {a:v}.4b[{l}]",
            acc = inout(vreg) acc,
            w = in(vreg) w,
            a = in(vreg) a,
            l = const L,
            options(pure, nomem, nostack, preserves_flags)
        );
        acc
    }

    /// `acc[i] += Σ_k w[4i + k] * a[4i + k]` (`sdot`, vector form).
    #[inline(always)]
    unsafe fn sdot(acc: int32x4_t, w: int8x16_t, a: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        core::arch::asm!(
            ".arch_extension dotprod",
            "sdot {acc:v}.4s, {w:v}.16b, {a:v}.16b",
            acc = inout(vreg) acc,
            w = in(vreg) w,
            a = in(vreg) a,
            options(pure, nomem, nostack, preserves_flags)
        );
        acc
    }

    /// One chunk of [`super::dense_int8`] on the 8-bit dot products, exact as the other sets:
    /// `y[r] += Σ_j weight[r][c0 + j] * codes[j]`; `codes.len() % 16 == 0` and at most
    /// [`super::INT8_CHUNK`], `weight` holds `y.len() * cols` bytes.
    ///
    /// Each int16 code splits into bytes, `x = 256 h + l` with `h = x >> 8` in -128..=127 and
    /// `l = x & 255`; `l` is unsigned, which `sdot` does not take, so it enters as `l - 128` and
    /// the `128 Σ w` it leaves out comes from a third dot product with ones:
    /// `Σ w x = 256 Σ w h + Σ w (l - 128) + 128 Σ w`. Every part, and their sum, stays below
    /// 2^31 for a chunk of 256 columns. Eight rows at a time: per 16 columns, 2 loads of the
    /// split codes, 8 of weights and 24 dot products (384 multiply-adds).
    pub unsafe fn dense_int8_chunk(weight: &[i8], cols: usize, c0: usize, codes: &[i16], y: &mut [f32]) {
        let (rows, n) = (y.len(), codes.len());
        debug_assert!(n % 16 == 0 && n <= super::INT8_CHUNK);
        let (mut high, mut low) = ([0i8; super::INT8_CHUNK], [0i8; super::INT8_CHUNK]);
        let bias = vdupq_n_s8(-128);
        let mut c = 0;
        while c < n {
            let a = vreinterpretq_s8_s16(vld1q_s16(codes.as_ptr().add(c)));
            let b = vreinterpretq_s8_s16(vld1q_s16(codes.as_ptr().add(c + 8)));
            // Little-endian halves: the odd bytes are the high ones.
            vst1q_s8(high.as_mut_ptr().add(c), vuzp2q_s8(a, b));
            vst1q_s8(low.as_mut_ptr().add(c), veorq_s8(vuzp1q_s8(a, b), bias));
            c += 16;
        }
        let (wp, hp, lp) = (weight.as_ptr(), high.as_ptr(), low.as_ptr());
        let ones = vdupq_n_s8(1);
        // `R` rows from row `r` (R a multiple of 4): 3 R int32 accumulators; then, per 4 rows,
        // their lanes summed pairwise into one vector of 4 row sums per part, combined, converted
        // and added to `y` 4 at a time (each lane as the scalar `y[r] += sum as f32`).
        let rows_at = |r: usize, y: &mut [f32], acc: &mut [[int32x4_t; 3]]| {
            let mut c = 0;
            while c < n {
                let (h, l) = (vld1q_s8(hp.add(c)), vld1q_s8(lp.add(c)));
                for (k, a) in acc.iter_mut().enumerate() {
                    let w = vld1q_s8(wp.add((r + k) * cols + c0 + c));
                    *a = [sdot(a[0], w, h), sdot(a[1], w, l), sdot(a[2], w, ones)];
                }
                c += 16;
            }
            for (g, four) in acc.chunks_exact(4).enumerate() {
                let part =
                    |i: usize| vpaddq_s32(vpaddq_s32(four[0][i], four[1][i]), vpaddq_s32(four[2][i], four[3][i]));
                let sum = vaddq_s32(vaddq_s32(vshlq_n_s32::<8>(part(0)), part(1)), vshlq_n_s32::<7>(part(2)));
                let out = y.as_mut_ptr().add(r + 4 * g);
                vst1q_f32(out, vaddq_f32(vld1q_f32(out), vcvtq_f32_s32(sum)));
            }
        };
        let zero = vdupq_n_s32(0);
        let mut r = 0;
        while r + 8 <= rows {
            rows_at(r, y, &mut [[zero; 3]; 8]);
            r += 8;
        }
        if r + 4 <= rows {
            rows_at(r, y, &mut [[zero; 3]; 4]);
            r += 4;
        }
        while r < rows {
            let mut a = [zero; 3];
            let mut c = 0;
            while c < n {
                let w = vld1q_s8(wp.add(r * cols + c0 + c));
                a = [sdot(a[0], w, vld1q_s8(hp.add(c))), sdot(a[1], w, vld1q_s8(lp.add(c))), sdot(a[2], w, ones)];
                c += 16;
            }
            y[r] += (256 * vaddvq_s32(a[0]) + vaddvq_s32(a[1]) + 128 * vaddvq_s32(a[2])) as f32;
            r += 1;
        }
    }

    /// 16 output channels' pooled values from the int32 sums of the four window positions
    /// (`acc[d][q]`: position `d`, channels `4q..4q + 4`): `max(0, max_d * (scale * x_scale) +
    /// bias)`, as the portable kernels compute them.
    #[inline(always)]
    unsafe fn store_pooled(
        acc: &[[int32x4_t; 4]; 4],
        scales: *const f32,
        bias: *const f32,
        xs: float32x4_t,
        out: *mut f32,
    ) {
        for q in 0..4 {
            let m = vmaxq_s32(vmaxq_s32(acc[0][q], acc[1][q]), vmaxq_s32(acc[2][q], acc[3][q]));
            let s = vmulq_f32(vld1q_f32(scales.add(4 * q)), xs);
            let v = vaddq_f32(vmulq_f32(vcvtq_f32_s32(m), s), vld1q_f32(bias.add(4 * q)));
            // `fmaxnm`: max(NaN, 0) is 0, as the portable `f32::max` gives.
            vst1q_f32(out.add(4 * q), vmaxnmq_f32(v, vdupq_n_f32(0.0)));
        }
    }

    /// See [`super::conv0_int8_relu_pool`]; `filters % 16 == 0`. Per pooled pixel: each window
    /// position's three kernel rows of four codes gathered into one vector (a group a row), then
    /// per 16 output channels 12 loads of weights and 48 dot products (the 4 positions, 4
    /// vectors of channels, 3 rows).
    pub unsafe fn conv0_int8_relu_pool(block: super::Int8Block, out: &mut [f32]) {
        let super::Int8Block { codes, side, weight, scales, x_scale, bias, filters, .. } = block;
        let (os, iw) = (side / 2, side + 2);
        let (cp, wp, sp, bp, op) = (codes.as_ptr(), weight.as_ptr(), scales.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let (zero, xs) = (vdupq_n_s32(0), vdupq_n_f32(x_scale));
        let row = |p: *const i8| core::ptr::read_unaligned(p.cast::<u32>());
        for py in 0..os {
            for px in 0..os {
                let mut a = [vdupq_n_s8(0); 4];
                for (d, a) in a.iter_mut().enumerate() {
                    let p = cp.add((2 * py + d / 2) * iw + 2 * px + d % 2);
                    let v = vsetq_lane_u32::<0>(row(p), vdupq_n_u32(0));
                    let v = vsetq_lane_u32::<1>(row(p.add(iw)), v);
                    *a = vreinterpretq_s8_u32(vsetq_lane_u32::<2>(row(p.add(2 * iw)), v));
                }
                let mut cb = 0;
                while cb < filters {
                    let mut acc = [[zero; 4]; 4];
                    macro_rules! kernel_row {
                        ($ky:literal) => {
                            let w = wp.add(($ky * filters + cb) * 4);
                            for q in 0..4 {
                                let wq = vld1q_s8(w.add(16 * q));
                                for d in 0..4 {
                                    acc[d][q] = sdot_lane::<$ky>(acc[d][q], wq, a[d]);
                                }
                            }
                        };
                    }
                    kernel_row!(0);
                    kernel_row!(1);
                    kernel_row!(2);
                    store_pooled(&acc, sp.add(cb), bp.add(cb), xs, op.add((py * os + px) * filters + cb));
                    cb += 16;
                }
            }
        }
    }

    /// See [`super::conv_int8_relu_pool`]; `filters % 16 == 0`, `cin % 16 == 0`. Per pooled
    /// pixel and 16 output channels: the four window positions times four vectors of 4 channels,
    /// 16 int32 accumulators; per tap and 16 input channels, one 16-byte load of each position's
    /// codes and 16 of weights feed 64 dot products (1,024 multiply-adds).
    pub unsafe fn conv_int8_relu_pool(block: super::Int8Block, out: &mut [f32]) {
        let super::Int8Block { codes, side, cin, weight, scales, x_scale, bias, filters } = block;
        let (os, iw, groups) = (side / 2, side + 2, cin / 4);
        let (cp, wp, sp, bp, op) = (codes.as_ptr(), weight.as_ptr(), scales.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        let (zero, xs) = (vdupq_n_s32(0), vdupq_n_f32(x_scale));
        for py in 0..os {
            for px in 0..os {
                let mut cb = 0;
                while cb < filters {
                    let mut acc = [[zero; 4]; 4];
                    for t in 0..9 {
                        let (ky, kx) = (t / 3, t % 3);
                        let row0 = cp.add(((2 * py + ky) * iw + 2 * px + kx) * cin);
                        let row1 = row0.add(iw * cin);
                        let p = [row0, row0.add(cin), row1, row1.add(cin)];
                        let taps = wp.add((t * groups * filters + cb) * 4);
                        let mut c = 0;
                        while c < cin {
                            let a = [
                                vld1q_s8(p[0].add(c)),
                                vld1q_s8(p[1].add(c)),
                                vld1q_s8(p[2].add(c)),
                                vld1q_s8(p[3].add(c)),
                            ];
                            macro_rules! group {
                                ($g:literal) => {
                                    let w = taps.add((c / 4 + $g) * filters * 4);
                                    for (q, wq) in
                                        [vld1q_s8(w), vld1q_s8(w.add(16)), vld1q_s8(w.add(32)), vld1q_s8(w.add(48))]
                                            .into_iter()
                                            .enumerate()
                                    {
                                        for d in 0..4 {
                                            acc[d][q] = sdot_lane::<$g>(acc[d][q], wq, a[d]);
                                        }
                                    }
                                };
                            }
                            group!(0);
                            group!(1);
                            group!(2);
                            group!(3);
                            c += 16;
                        }
                    }
                    store_pooled(&acc, sp.add(cb), bp.add(cb), xs, op.add((py * os + px) * filters + cb));
                    cb += 16;
                }
            }
        }
    }
}

/// The SIMD sets this machine should run, found by std's detection (not the core's): AVX2 + FMA
/// on x86-64 where std sees both; NEON on AArch64, and NEON with dot products where std sees
/// them. With the reason for each, for the reports.
#[cfg(test)]
fn simd_sets() -> std::vec::Vec<(Kernels, &'static str)> {
    #[allow(unused_mut)]
    let mut sets = std::vec::Vec::new();
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        let k = Kernels::avx2_fma().expect("std sees AVX2 and FMA: the core's detection must too");
        sets.push((k, "std detected avx2 and fma"));
    }
    #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
    {
        sets.push((Kernels::neon().expect("an AArch64 target with NEON"), "NEON is part of the target"));
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            // SAFETY: std detected the dot-product instructions.
            sets.push((unsafe { Kernels::neon_dot_unchecked() }, "std detected dotprod"));
        } else {
            std::eprintln!("kernel sets: no dotprod on this CPU: neon-dot not tested");
        }
    }
    sets
}

/// The sets that `test` compares with the portable set, each different from it, reported on
/// stderr (`--nocapture` shows it): every SIMD set this machine should run. Fails where such a
/// machine's detection would hand out the portable set (a comparison of a set with itself); empty
/// only where the machine has no SIMD set (the caller then compares nothing with the portable
/// set, and says so).
#[cfg(test)]
pub(crate) fn sets_under_test(test: &str) -> std::vec::Vec<Kernels> {
    let sets = simd_sets();
    if !sets.is_empty() {
        assert_ne!(
            Kernels::detect(),
            Kernels::PORTABLE,
            "{test}: this machine should run {} but detection hands out the portable set",
            sets[0].0.name()
        );
        assert_eq!(Kernels::detect(), sets[0].0, "{test}: detection picks the first SIMD set");
    }
    for (k, why) in &sets {
        assert_ne!(*k, Kernels::PORTABLE, "{test}: the portable set compared with itself");
        std::eprintln!("kernel sets: {test}: portable vs {} ({why})", k.name());
    }
    if sets.is_empty() {
        std::eprintln!("kernel sets: {test}: portable only, no SIMD set on this machine");
    }
    sets.into_iter().map(|(k, _)| k).collect()
}

/// The portable set, then every set of [`sets_under_test`]: what the tests against the
/// definitions run.
#[cfg(test)]
pub(crate) fn all_sets(test: &str) -> std::vec::Vec<Kernels> {
    let mut sets = std::vec![Kernels::PORTABLE];
    sets.extend(sets_under_test(test));
    sets
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_detection_hands_out_the_simd_tokens() {
        // Safe code has four ways to a token: the portable set, detection, and the checked
        // constructors; they agree with each other and with the CPU.
        assert_eq!(Kernels::PORTABLE.name(), "portable");
        let (avx2, neon) = (Kernels::avx2_fma(), Kernels::neon());
        assert!(avx2.is_none() || neon.is_none(), "one architecture");
        match avx2.or(neon) {
            Some(k) => assert_eq!(k, Kernels::detect()),
            None => assert_eq!(Kernels::detect(), Kernels::PORTABLE),
        }
        assert_eq!(avx2.map(Kernels::name).unwrap_or("avx2-fma"), "avx2-fma");
        assert_eq!(neon.map(Kernels::name).unwrap_or("neon"), "neon");
        assert_eq!(neon.is_some(), cfg!(all(target_arch = "aarch64", target_feature = "neon")));
        // SAFETY: only named, never run.
        let dot = unsafe { Kernels::neon_dot_unchecked() };
        assert_eq!(dot.name(), "neon-dot");
        assert_ne!(Some(dot), Kernels::neon(), "dot products are a set of their own");
    }

    /// Says which sets the comparison tests compare on this machine (`--nocapture` shows it;
    /// `tools/aarch64.sh` prints it per CPU model), failing where it would be the portable set
    /// with itself on a machine that has SIMD.
    #[test]
    fn kernel_sets_under_test() {
        let sets = sets_under_test("kernel_sets_under_test");
        let names: std::vec::Vec<&str> = sets.iter().map(|k| k.name()).collect();
        std::println!(
            "kernel sets: portable vs {}",
            if names.is_empty() { "nothing (no SIMD set on this machine)".into() } else { names.join(", ") }
        );
        if cfg!(target_arch = "aarch64") {
            assert!(names.contains(&"neon"), "AArch64 always has NEON: {names:?}");
        }
    }

    #[test]
    fn exp_is_accurate() {
        let mut x = -80.0f32;
        while x < 80.0 {
            let (got, want) = (exp(x), libm::expf(x));
            assert!(((got - want) / want).abs() < 1e-6, "exp({x}) = {got}, libm {want}");
            x += 0.173;
        }
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0);
        assert!((tanh(0.3) - libm::tanhf(0.3)).abs() < 1e-6);
        assert!((tanh(-9.0) + 1.0).abs() < 1e-6);
    }

    fn lcg(seed: &mut u32) -> f32 {
        *seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (*seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    }

    /// conv3x3 + bias + ReLU + max-pool 2x2 of a zero-padded input, by its definition.
    fn reference_conv(
        input: &[f32],
        side: usize,
        cin: usize,
        weight: &[f32],
        bias: &[f32],
        f: usize,
    ) -> std::vec::Vec<f32> {
        reference_pool(&reference_conv_full(input, side, cin, weight, bias, f), side, f, None)
    }

    /// The unpooled convolution `conv(x) + bias` of a zero-padded `[side + 2][side + 2][cin]`
    /// input, by its definition: `[side][side][f]`.
    fn reference_conv_full(
        input: &[f32],
        side: usize,
        cin: usize,
        weight: &[f32],
        bias: &[f32],
        f: usize,
    ) -> std::vec::Vec<f32> {
        let iw = side + 2;
        let mut out = std::vec![0f32; side * side * f];
        for y in 0..side {
            for x in 0..side {
                for o in 0..f {
                    let mut s = bias[o];
                    for ky in 0..3 {
                        for kx in 0..3 {
                            for c in 0..cin {
                                s += input[((y + ky) * iw + x + kx) * cin + c]
                                    * weight[((ky * 3 + kx) * cin + c) * f + o];
                            }
                        }
                    }
                    out[(y * side + x) * f + o] = s;
                }
            }
        }
        out
    }

    /// Each 2x2 window's `max(0, max(full + skip))` of a `[side][side][f]` map.
    fn reference_pool(full: &[f32], side: usize, f: usize, skip: Option<&[f32]>) -> std::vec::Vec<f32> {
        let os = side / 2;
        let mut out = std::vec![0f32; os * os * f];
        for py in 0..os {
            for px in 0..os {
                for o in 0..f {
                    let at = |y: usize, x: usize| {
                        let i = (y * side + x) * f + o;
                        full[i] + skip.map_or(0.0, |s| s[i])
                    };
                    let m = at(2 * py, 2 * px)
                        .max(at(2 * py, 2 * px + 1))
                        .max(at(2 * py + 1, 2 * px))
                        .max(at(2 * py + 1, 2 * px + 1));
                    out[(py * os + px) * f + o] = m.max(0.0);
                }
            }
        }
        out
    }

    /// A random `[side][side][cin]` input, plain and zero-padded by one pixel, its values `lcg`'s
    /// minus `shift`.
    fn random_input(side: usize, cin: usize, seed: &mut u32, shift: f32) -> (std::vec::Vec<f32>, std::vec::Vec<f32>) {
        let mut padded = std::vec![0f32; (side + 2) * (side + 2) * cin];
        let mut plain = std::vec![0f32; side * side * cin];
        for y in 0..side {
            for x in 0..side {
                for c in 0..cin {
                    let v = lcg(seed) - shift;
                    padded[((y + 1) * (side + 2) + x + 1) * cin + c] = v;
                    plain[(y * side + x) * cin + c] = v;
                }
            }
        }
        (plain, padded)
    }

    /// `[3][3][cin][f]` filters in the Winograd domain `[16][cin][f]`, as the export writes them.
    fn winograd_domain(weight: &[f32], cin: usize, f: usize) -> std::vec::Vec<f32> {
        let mut u = std::vec![0f32; 16 * cin * f];
        for c in 0..cin {
            for o in 0..f {
                let g: [f32; 9] = core::array::from_fn(|k| weight[(k * cin + c) * f + o]);
                for (xi, value) in super::super::format::winograd_filter(&g).iter().enumerate() {
                    u[(xi * cin + c) * f + o] = *value;
                }
            }
        }
        u
    }

    #[test]
    fn every_conv_kernel_matches_the_definition() {
        let sets = all_sets("every_conv_kernel_matches_the_definition");
        let mut seed = 7;
        for (side, cin, f) in [(8, 1, 16), (8, 3, 32), (4, 32, 32), (6, 2, 10), (6, 5, 48)] {
            let iw = side + 2;
            let mut input = std::vec![0f32; iw * iw * cin];
            for y in 1..=side {
                for x in 1..=side {
                    for c in 0..cin {
                        input[(y * iw + x) * cin + c] = lcg(&mut seed);
                    }
                }
            }
            let weight: std::vec::Vec<f32> = (0..9 * cin * f).map(|_| lcg(&mut seed)).collect();
            let bias: std::vec::Vec<f32> = (0..f).map(|_| lcg(&mut seed)).collect();
            let want = reference_conv(&input, side, cin, &weight, &bias, f);
            let mut portable = [std::vec::Vec::new(), std::vec::Vec::new()];
            for &k in &sets {
                for pad in [0, 1] {
                    let (os, ow) = (side / 2, side / 2 + 2 * pad);
                    let mut out = std::vec![0f32; ow * ow * f];
                    conv_relu_pool(k, &input, side, cin, &weight, &bias, f, &mut out, pad);
                    if k == Kernels::PORTABLE {
                        portable[pad] = out.clone();
                    }
                    for (i, (g, p)) in out.iter().zip(&portable[pad]).enumerate() {
                        assert!(
                            (g - p).abs() < 1e-5,
                            "{} vs portable, side {side} cin {cin} f {f} at {i}: {g} vs {p}",
                            k.name()
                        );
                    }
                    for py in 0..os {
                        for px in 0..os {
                            for o in 0..f {
                                let got = out[((py + pad) * ow + px + pad) * f + o];
                                let w = want[(py * os + px) * f + o];
                                assert!((got - w).abs() < 1e-5, "{k:?} side {side} cin {cin} f {f}: {got} vs {w}");
                            }
                        }
                    }
                    if pad == 1 {
                        assert!(out[..ow * f].iter().all(|&v| v == 0.0), "the border stays zero");
                    }
                }
            }
        }
    }

    #[test]
    fn every_winograd_kernel_matches_the_definition() {
        let sets = all_sets("every_winograd_kernel_matches_the_definition");
        let mut seed = 11;
        for (side, cin, f) in [(16, 32, 32), (8, 8, 16), (4, 32, 32), (2, 16, 16), (6, 3, 10), (6, 4, 16), (10, 12, 48)]
        {
            let (plain, padded) = random_input(side, cin, &mut seed, 0.0);
            let weight: std::vec::Vec<f32> = (0..9 * cin * f).map(|_| lcg(&mut seed)).collect();
            let bias: std::vec::Vec<f32> = (0..f).map(|_| lcg(&mut seed)).collect();
            let u = winograd_domain(&weight, cin, f);
            let want = reference_conv(&padded, side, cin, &weight, &bias, f);
            let mut portable = std::vec::Vec::new();
            for &k in &sets {
                let mut out = std::vec![0f32; (side / 2) * (side / 2) * f];
                let mut scratch = std::vec![0f32; 16 * TILES * (cin + f)];
                winograd(k, &plain, side, cin, &u, &bias, f, WinogradOut::ReluPool(&mut out), &mut scratch);
                if k == Kernels::PORTABLE {
                    portable = out.clone();
                }
                for (i, (g, p)) in out.iter().zip(&portable).enumerate() {
                    assert!(
                        (g - p).abs() < 1e-5,
                        "{} vs portable, side {side} cin {cin} f {f} at {i}: {g} vs {p}",
                        k.name()
                    );
                }
                for (i, (g, w)) in out.iter().zip(&want).enumerate() {
                    assert!((g - w).abs() < 1e-4, "{k:?} side {side} cin {cin} f {f} at {i}: {g} vs {w}");
                }
            }
        }
    }

    /// The residual block's pieces against their definitions, on every kernel set: the direct
    /// unpooled convolution, and the Winograd convolution reading its input rectified, writing
    /// every output unpooled, or adding a skip before the ReLU and the pooling.
    #[test]
    fn every_residual_kernel_matches_the_definition() {
        let sets = all_sets("every_residual_kernel_matches_the_definition");
        let mut seed = 23;
        for (side, cin, f) in [(16, 16, 16), (8, 32, 32), (6, 3, 10), (4, 8, 48), (2, 1, 16)] {
            // Values of both signs, so that the rectified input differs from the plain one.
            let (plain, padded) = random_input(side, cin, &mut seed, 0.2);
            let rectified: std::vec::Vec<f32> = padded.iter().map(|v| v.max(0.0)).collect();
            let weight: std::vec::Vec<f32> = (0..9 * cin * f).map(|_| lcg(&mut seed)).collect();
            let bias: std::vec::Vec<f32> = (0..f).map(|_| lcg(&mut seed)).collect();
            let skip: std::vec::Vec<f32> = (0..side * side * f).map(|_| lcg(&mut seed)).collect();
            let u = winograd_domain(&weight, cin, f);
            let full = reference_conv_full(&padded, side, cin, &weight, &bias, f);
            let pooled_with_skip =
                reference_pool(&reference_conv_full(&rectified, side, cin, &weight, &bias, f), side, f, Some(&skip));
            let os = side / 2;
            let close = |what: &str, k: Kernels, got: &[f32], want: &[f32]| {
                for (i, (g, w)) in got.iter().zip(want).enumerate() {
                    assert!(
                        (g - w).abs() < 1e-4,
                        "{what}, {} side {side} cin {cin} f {f} at {i}: {g} vs {w}",
                        k.name()
                    );
                }
            };
            for &k in &sets {
                let mut direct = std::vec![0f32; side * side * f];
                conv3x3_full(k, &padded, side, cin, &weight, &bias, f, &mut direct);
                close("direct unpooled", k, &direct, &full);
                let mut scratch = std::vec![0f32; 16 * TILES * (cin + f)];
                let mut out = std::vec![0f32; side * side * f];
                winograd(k, &plain, side, cin, &u, &bias, f, WinogradOut::Full(&mut out), &mut scratch);
                close("winograd unpooled", k, &out, &full);
                let mut out = std::vec![0f32; os * os * f];
                let target = WinogradOut::SkipReluPool { skip: &skip, out: &mut out };
                winograd(k, &plain, side, cin, &u, &bias, f, target, &mut scratch);
                close("winograd rectified input, skip, pooled", k, &out, &pooled_with_skip);
            }
        }
    }

    #[test]
    fn every_dense_kernel_matches_the_definition() {
        let sets = all_sets("every_dense_kernel_matches_the_definition");
        let mut seed = 3;
        for (rows, cols) in [(25, 256), (7, 48), (5, 13), (3, 16), (8, 80)] {
            let w: std::vec::Vec<f32> = (0..rows * cols).map(|_| lcg(&mut seed)).collect();
            let b: std::vec::Vec<f32> = (0..rows).map(|_| lcg(&mut seed)).collect();
            let x: std::vec::Vec<f32> = (0..cols).map(|_| lcg(&mut seed)).collect();
            let mut portable = [std::vec::Vec::new(), std::vec::Vec::new()];
            for &k in &sets {
                for relu in [false, true] {
                    let mut y = std::vec![0f32; rows];
                    dense(k, &w, &b, &x, &mut y, relu);
                    if k == Kernels::PORTABLE {
                        portable[relu as usize] = y.clone();
                    }
                    for (r, (g, p)) in y.iter().zip(&portable[relu as usize]).enumerate() {
                        assert!((g - p).abs() < 1e-5, "{} vs portable, {rows}x{cols} row {r}: {g} vs {p}", k.name());
                    }
                    for r in 0..rows {
                        let mut want = b[r] + (0..cols).map(|c| w[r * cols + c] * x[c]).sum::<f32>();
                        if relu {
                            want = want.max(0.0);
                        }
                        assert!((y[r] - want).abs() < 1e-4, "{k:?} {rows}x{cols} row {r}: {} vs {want}", y[r]);
                    }
                }
            }
        }
    }

    /// Checks the pooled outputs of an int8 convolution (`[os][os][filters]`) against the integer
    /// definition: `sum(y, x, o)` is the exact sum of output channel `o` at window position
    /// `(y, x)`, each pooled value `max(0, max of its window * scale * x_scale + bias)`.
    #[allow(clippy::too_many_arguments)]
    fn check_int8_pooled(
        k: Kernels,
        out: &[f32],
        os: usize,
        filters: usize,
        scales: &[f32],
        x_scale: f32,
        b: &[f32],
        sum: impl Fn(usize, usize, usize) -> i64,
    ) {
        for py in 0..os {
            for px in 0..os {
                for o in 0..filters {
                    let best = (0..4).map(|d| sum(2 * py + d / 2, 2 * px + d % 2, o)).max().unwrap();
                    let want = (best as f64 * scales[o] as f64 * x_scale as f64 + b[o] as f64).max(0.0);
                    let got = out[(py * os + px) * filters + o] as f64;
                    assert!((got - want).abs() < 1e-5 * (1.0 + want.abs()), "{k:?} ({py},{px},{o}): {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn every_int8_conv_kernel_matches_the_integer_definition() {
        let sets = all_sets("every_int8_conv_kernel_matches_the_integer_definition");
        // Exact integer sums: every set gives the portable set's bits, and both the definition's
        // value (f64) to f32 rounding; shapes that the dot-product kernel takes (16 | cin, 16 |
        // filters) and ones it leaves to the portable kernel; saturated input codes.
        let mut seed = 11;
        for (side, cin, filters) in [(8, 32, 32), (4, 16, 48), (4, 64, 64), (2, 4, 8), (6, 12, 20)] {
            let input: std::vec::Vec<f32> = (0..side * side * cin).map(|_| lcg(&mut seed).abs() * 3.0).collect();
            let x_scale = 2.0 / 127.0; // inputs above 2 saturate at code 127
            let mut codes = std::vec![1i8; (side + 2) * (side + 2) * cin];
            quantize_padded_i8(Kernels::PORTABLE, &input, side, cin, 1.0 / x_scale, &mut codes);
            let w: std::vec::Vec<i8> = (0..9 * cin * filters).map(|_| (lcg(&mut seed) * 254.0) as i8).collect();
            let scales: std::vec::Vec<f32> = (0..filters).map(|_| 0.001 + lcg(&mut seed).abs() * 0.01).collect();
            let b: std::vec::Vec<f32> = (0..filters).map(|_| lcg(&mut seed) * 0.5).collect();
            let os = side / 2;
            let (iw, groups) = (side + 2, cin / 4);
            let code = |y: usize, x: usize, c: usize| codes[(y * iw + x) * cin + c] as i64;
            let mut portable = std::vec::Vec::new();
            for &k in &sets {
                let mut out = std::vec![f32::NAN; os * os * filters];
                let block =
                    Int8Block { codes: &codes, side, cin, weight: &w, scales: &scales, x_scale, bias: &b, filters };
                conv_int8_relu_pool(k, block, &mut out);
                if k == Kernels::PORTABLE {
                    portable = out.clone();
                }
                assert_eq!(out, portable, "{} vs portable, {side}x{side}x{cin} -> {filters}", k.name());
                check_int8_pooled(k, &out, os, filters, &scales, x_scale, &b, |y, x, o| {
                    let tap = |t: usize, c: usize| w[((t * groups + c / 4) * filters + o) * 4 + c % 4] as i64;
                    (0..9)
                        .flat_map(|t| (0..cin).map(move |c| (t, c)))
                        .map(|(t, c)| tap(t, c) * code(y + t / 3, x + t % 3, c))
                        .sum()
                });
            }
        }
        // The border is zero whatever the buffer held, and codes saturate at ±127.
        let mut codes = [9i8; 16];
        quantize_padded_i8(Kernels::PORTABLE, &[1.0, 300.0, -300.0, 0.5], 2, 1, 1.0, &mut codes);
        assert_eq!(codes, [0, 0, 0, 0, 0, 1, 127, 0, 0, -127, 1, 0, 0, 0, 0, 0]);
        // Every set quantises alike, the edge cases included: the largest value below 0.5 (whose
        // sum with 0.5 rounds up to 1 in f32: it must give 0), halves, -0.0, saturation, NaN,
        // infinities.
        let mut specials = std::vec![0.49999997f32, -0.49999997, 0.5, -0.5, 1.5, -2.5, -0.0, 126.5, 127.5, 1e9, -1e9];
        specials.extend([f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 3.0e-39, 64.25]);
        let mut seed = 23;
        let (side, c) = (4, 16);
        let mut input: std::vec::Vec<f32> = (0..side * side * c).map(|_| lcg(&mut seed) * 200.0).collect();
        input[..specials.len()].copy_from_slice(&specials);
        let mut portable = std::vec![0i8; (side + 2) * (side + 2) * c];
        quantize_padded_i8(Kernels::PORTABLE, &input, side, c, 1.0, &mut portable);
        let want = [0, 0, 1, -1, 2, -3, 0, 127, 127, 127, -127, 0, 127, -127, 0, 64];
        for (i, (&v, &q)) in specials.iter().zip(&want).enumerate() {
            assert_eq!((portable[(side + 2 + 1) * c + i], quantize_i8(v, 1.0)), (q, q), "{v}");
        }
        for k in sets_under_test("quantize_padded_i8") {
            let mut codes = std::vec![5i8; portable.len()];
            quantize_padded_i8(k, &input, side, c, 1.0, &mut codes);
            assert_eq!(codes, portable, "{} vs portable", k.name());
        }
        assert_eq!(quantize_i8(f32::NAN, 1.0), 0);
        assert_eq!(quantize_i8(-2.5, 1.0), -3);
    }

    #[test]
    fn every_block0_int8_kernel_matches_the_integer_definition() {
        let sets = all_sets("every_block0_int8_kernel_matches_the_integer_definition");
        // One input channel, each kernel row a group of four codes whose fourth weight is 0: the
        // integer definition over the 9 taps, every set the portable set's bits, and the slack
        // past the codes (any value) never counts.
        let mut seed = 17;
        for (side, filters) in [(8, 32), (4, 16), (6, 20), (32, 32)] {
            let view: std::vec::Vec<f32> = (0..side * side).map(|_| lcg(&mut seed).abs() * 1.2).collect();
            let x_scale = 1.0 / 127.0; // pixels above 1 saturate
            let padded = (side + 2) * (side + 2);
            let mut codes = std::vec![0i8; padded + super::super::format::VIEW_CODE_SLACK];
            quantize_padded_i8(Kernels::PORTABLE, &view, side, 1, 1.0 / x_scale, &mut codes);
            codes[padded..].fill(-99);
            let mut w: std::vec::Vec<i8> = (0..12 * filters).map(|_| (lcg(&mut seed) * 254.0) as i8).collect();
            for g in 0..3 * filters {
                w[4 * g + 3] = 0;
            }
            let scales: std::vec::Vec<f32> = (0..filters).map(|_| 0.001 + lcg(&mut seed).abs() * 0.01).collect();
            let b: std::vec::Vec<f32> = (0..filters).map(|_| lcg(&mut seed) * 0.5).collect();
            let (os, iw) = (side / 2, side + 2);
            let mut portable = std::vec::Vec::new();
            for &k in &sets {
                let mut out = std::vec![f32::NAN; os * os * filters];
                let block =
                    Int8Block { codes: &codes, side, cin: 1, weight: &w, scales: &scales, x_scale, bias: &b, filters };
                conv0_int8_relu_pool(k, block, &mut out);
                if k == Kernels::PORTABLE {
                    portable = out.clone();
                }
                assert_eq!(out, portable, "{} vs portable, {side}x{side} -> {filters}", k.name());
                check_int8_pooled(k, &out, os, filters, &scales, x_scale, &b, |y, x, o| {
                    let tap = |t: usize| w[((t / 3) * filters + o) * 4 + t % 3] as i64;
                    (0..9).map(|t| tap(t) * codes[(y + t / 3) * iw + x + t % 3] as i64).sum()
                });
            }
        }
    }

    #[test]
    #[should_panic(expected = "overflows")]
    fn kernel_buffer_checks_do_not_wrap() {
        // (2^60)^2 wraps to 0 in usize: a wrapped check would pass these buffers, and the
        // dot-product kernel would read 2^60 bytes past them.
        let (codes, w, scales, b) = ([0i8; 64], [0i8; 192], [1f32; 16], [0f32; 16]);
        let side = (1usize << 60) - 2;
        let block =
            Int8Block { codes: &codes, side, cin: 1, weight: &w, scales: &scales, x_scale: 1.0, bias: &b, filters: 16 };
        conv0_int8_relu_pool(Kernels::detect(), block, &mut [0f32; 16]);
    }

    #[test]
    fn every_int8_dense_kernel_matches_the_integer_definition() {
        let sets = all_sets("every_int8_dense_kernel_matches_the_integer_definition");
        // Exact integer arithmetic: the kernels agree with the definition to f32 rounding,
        // across chunk boundaries (cols above INT8_CHUNK), odd row counts and saturated inputs.
        let mut seed = 5;
        for (rows, cols) in [(25, 256), (7, 48), (6, 528), (5, 13), (3, 32)] {
            let w: std::vec::Vec<i8> = (0..rows * cols).map(|_| (lcg(&mut seed) * 254.0) as i8).collect();
            let scales: std::vec::Vec<f32> = (0..rows).map(|_| 0.01 + lcg(&mut seed).abs() * 0.01).collect();
            let b: std::vec::Vec<f32> = (0..rows).map(|_| lcg(&mut seed)).collect();
            let mut x: std::vec::Vec<f32> = (0..cols).map(|_| lcg(&mut seed) * 2.0).collect();
            x[0] = 50.0; // beyond the scale's range: saturates at the largest code
            x[1] = -50.0; // and the smallest (the byte split's extremes)
            let x_scale = 1.0 / 16384.0;
            let mut portable = [std::vec::Vec::new(), std::vec::Vec::new()];
            for &k in &sets {
                for relu in [false, true] {
                    let mut y = std::vec![0f32; rows];
                    dense_int8(k, &w, &scales, &b, &x, x_scale, &mut y, relu);
                    if k == Kernels::PORTABLE {
                        portable[relu as usize] = y.clone();
                    }
                    // The same int32 sums, converted and scaled alike: the same bits.
                    assert_eq!(y, portable[relu as usize], "{} vs portable, {rows}x{cols}", k.name());
                    for r in 0..rows {
                        let sum: i64 =
                            (0..cols).map(|c| w[r * cols + c] as i64 * quantize_i16(x[c], 1.0 / x_scale) as i64).sum();
                        let mut want = sum as f64 * scales[r] as f64 * x_scale as f64 + b[r] as f64;
                        if relu {
                            want = want.max(0.0);
                        }
                        let tolerance = 1e-5 * (1.0 + want.abs());
                        assert!(
                            ((y[r] as f64) - want).abs() < tolerance,
                            "{k:?} {rows}x{cols} row {r}: {} vs {want}",
                            y[r]
                        );
                    }
                }
            }
        }
        assert_eq!(quantize_i16(1e9, 1.0), 32767);
        assert_eq!(quantize_i16(-1e9, 1.0), -32767);
        assert_eq!(quantize_i16(f32::NAN, 1.0), 0);
        assert_eq!(quantize_i16(2.5, 1.0), 3);
        assert_eq!(quantize_i16(-2.5, 1.0), -3);
    }
}
