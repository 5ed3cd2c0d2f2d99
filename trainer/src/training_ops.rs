//! CPU kernels that candle lacks or gets wrong, as custom ops (F32 and F64).
//!
//! The encoder runs on channel-major activations `[C, B, H, W]`, where a 3x3 convolution is one
//! matrix product with no transpose in between. candle's backward zero-fills and accumulates a
//! gradient buffer per graph node (its ReLU backward alone allocates five full-size tensors), so
//! a training block is one node:
//! - [`conv_block_train`]: Conv3x3 + training-mode BatchNorm + ReLU + 2x2 max pooling, with the
//!   closed-form batch-norm backward; the pre-activation is kept by the op, out of the graph.
//! - [`conv3x3`]: a 3x3 convolution with padding 1 as `unfold` (im2col) and one GEMM; its
//!   backward is two GEMMs and a `fold` (candle's own convolution backward runs a direct
//!   transposed convolution that dominated training time). Deployment mode.
//! - [`max_pool2x2`]: 2x2 max pooling with a gradient that is right also at ties (deployment
//!   mode, where batch norm uses the running statistics).
//!
//! Max pooling: candle's `max_pool2d` backward scales the gradient by the fraction of tied maxima (a quarter of
//! the right value for a unique maximum), and `max` over a dimension hands the full gradient to
//! every tied element. Ties are common here: the black background makes whole windows equal. These
//! ops split each window's gradient evenly among its maxima (a proper subgradient that sums to
//! one per window).

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

/// `[B, C, H, W]` (H, W even) to `[B, C, H/2, W/2]`, the maximum of each 2x2 window.
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if h % 2 != 0 || w % 2 != 0 {
        candle_core::bail!("max_pool2x2 needs even height and width, got {h}x{w}");
    }
    x.contiguous()?.apply_op1(MaxPool)
}

struct MaxPool;
struct MaxPoolBackward;

fn dims(layout: &Layout) -> Result<(usize, usize, usize, usize, usize)> {
    let (b, c, h, w) = layout.shape().dims4()?;
    let (start, _) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("max_pool2x2: input must be contiguous".into()))?;
    Ok((b * c, h, w, start, h * w))
}

macro_rules! pool_forward {
    ($data:expr, $layout:expr) => {{
        let (planes, h, w, start, plane) = dims($layout)?;
        let data = &$data[start..start + planes * plane];
        let (oh, ow) = (h / 2, w / 2);
        let mut out = Vec::with_capacity(planes * oh * ow);
        for p in 0..planes {
            let base = &data[p * plane..(p + 1) * plane];
            for y in 0..oh {
                let (r0, r1) = (&base[2 * y * w..2 * y * w + w], &base[(2 * y + 1) * w..(2 * y + 2) * w]);
                for x in 0..ow {
                    let a = r0[2 * x].max(r0[2 * x + 1]);
                    let b = r1[2 * x].max(r1[2 * x + 1]);
                    out.push(a.max(b));
                }
            }
        }
        out
    }};
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool-2x2"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = layout.shape().dims4()?;
        let shape = Shape::from((b, c, h / 2, w / 2));
        match storage {
            CpuStorage::F32(d) => Ok((CpuStorage::F32(pool_forward!(d, layout)), shape)),
            CpuStorage::F64(d) => Ok((CpuStorage::F64(pool_forward!(d, layout)), shape)),
            _ => candle_core::bail!("max_pool2x2 supports F32 and F64"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &MaxPoolBackward)?))
    }
}

macro_rules! pool_backward {
    ($data:expr, $layout:expr, $grad:expr, $glayout:expr, $t:ty) => {{
        let (planes, h, w, start, plane) = dims($layout)?;
        let data = &$data[start..start + planes * plane];
        let (gstart, _) = $glayout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("gradient must be contiguous".into()))?;
        let (oh, ow) = (h / 2, w / 2);
        let grad = &$grad[gstart..gstart + planes * oh * ow];
        let mut out: Vec<$t> = vec![0 as $t; planes * plane];
        for p in 0..planes {
            for y in 0..oh {
                for x in 0..ow {
                    let at = [
                        p * plane + 2 * y * w + 2 * x,
                        p * plane + 2 * y * w + 2 * x + 1,
                        p * plane + (2 * y + 1) * w + 2 * x,
                        p * plane + (2 * y + 1) * w + 2 * x + 1,
                    ];
                    let m = data[at[0]].max(data[at[1]]).max(data[at[2]].max(data[at[3]]));
                    let ties = at.iter().filter(|&&i| data[i] == m).count();
                    let g = grad[p * oh * ow + y * ow + x] / ties as $t;
                    for &i in &at {
                        if data[i] == m {
                            out[i] = g;
                        }
                    }
                }
            }
        }
        out
    }};
}

impl CustomOp2 for MaxPoolBackward {
    fn name(&self) -> &'static str {
        "max-pool-2x2-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let shape = l1.shape().clone();
        match (s1, s2) {
            (CpuStorage::F32(d), CpuStorage::F32(g)) => Ok((CpuStorage::F32(pool_backward!(d, l1, g, l2, f32)), shape)),
            (CpuStorage::F64(d), CpuStorage::F64(g)) => Ok((CpuStorage::F64(pool_backward!(d, l1, g, l2, f64)), shape)),
            _ => candle_core::bail!("max_pool2x2 backward supports F32 and F64"),
        }
    }
}

/// `dst [m, n]` (row-major) `= lhs [m, k] x rhs [k, n]`, added to `dst` when `accumulate`; each
/// operand given as a slice with its row and column strides, so transposes cost nothing. Runs on
/// candle's thread count (`RAYON_NUM_THREADS`).
#[allow(clippy::too_many_arguments)]
fn matmul_into<T: Element>(
    dst: &mut [T],
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
    lhs: &[T],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rs: usize, cs: usize, rows: usize, cols: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(dst.len() >= m * n, "matmul destination too small");
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(T::from(0.0));
        }
        return;
    }
    assert!(lhs.len() > last(lhs_rs, lhs_cs, m, k), "matmul left operand too small");
    assert!(rhs.len() > last(rhs_rs, rhs_cs, k, n), "matmul right operand too small");
    let threads = candle_core::utils::get_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the asserts above keep every strided access of the three operands inside its slice,
    // and `dst` is borrowed mutably, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            T::from(1.0),
            T::from(1.0),
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// 3x3 convolution, stride 1, zero padding 1, on channel-major activations: `x [C, B, H, W]`,
/// `weight [O, C, 3, 3]`, `bias [O]` to `[O, B, H, W]`. One graph node each way: the forward is
/// `weight [O, C*9] x unfold(x) [C*9, B*H*W]`, the backward two matrix products and a `fold`, and
/// the unfolded columns never enter candle's graph (whose backward would zero-fill and accumulate
/// a gradient nine times the size of `x`). Channel-major keeps the product's output in place:
/// no transpose between layers.
pub fn conv3x3(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    check_conv3x3("conv3x3", x, weight, bias)?;
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, Conv3x3)
}

/// Checks that `weight [O, C, 3, 3]` and `bias [O]` fit `x [C, ..]`; returns `O`.
fn check_conv3x3(what: &str, x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<usize> {
    let (c, _, _, _) = x.dims4()?;
    let (o, wc, kh, kw) = weight.dims4()?;
    if (wc, kh, kw) != (c, 3, 3) || bias.dims1()? != o {
        candle_core::bail!(
            "{what}: weight {:?} and bias {:?} do not fit {c} input channels",
            weight.dims(),
            bias.dims()
        );
    }
    Ok(o)
}

/// [`check_conv3x3`], and that the batch norm's `[O]` weight and bias fit; returns `O`.
fn check_block(
    what: &str,
    x: &Tensor,
    conv_weight: &Tensor,
    conv_bias: &Tensor,
    bn_weight: &Tensor,
    bn_bias: &Tensor,
) -> Result<usize> {
    let o = check_conv3x3(what, x, conv_weight, conv_bias)?;
    if bn_weight.dims1()? != o || bn_bias.dims1()? != o {
        candle_core::bail!(
            "{what}: {o} channels, but batch-norm weight {:?} and bias {:?}",
            bn_weight.dims(),
            bn_bias.dims()
        );
    }
    Ok(o)
}

struct Conv3x3;
/// `(x, weight, dy)` to `[dx (C*B*H*W) | dweight (O*C*9) | dbias (O)]`.
struct Conv3x3Backward;

fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> Result<&'a [T]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{what}: input must be contiguous")))?;
    Ok(&data[start..end])
}

/// The element types of the kernels, each with a per-thread scratch buffer for the unfolded
/// columns (tens of MB for a batch of views, used once per call: a fresh allocation each time
/// would pay for zeroing new pages).
trait Element:
    Copy
    + 'static
    + From<f32>
    + Into<f64>
    + PartialOrd
    + std::ops::AddAssign
    + std::ops::Add<Output = Self>
    + std::ops::Mul<Output = Self>
{
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
    fn from_f64(v: f64) -> Self;
    /// The sum and the sum of squares of a block of at most a few thousand values (F32 sums in
    /// eight lanes, so that they vectorise).
    fn sum_and_squares(block: &[Self]) -> (f64, f64);
}

thread_local! {
    static SCRATCH_F32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    static SCRATCH_F64: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

macro_rules! element {
    ($t:ty, $scratch:ident) => {
        impl Element for $t {
            fn from_f64(v: f64) -> Self {
                v as $t
            }

            fn sum_and_squares(block: &[Self]) -> (f64, f64) {
                const LANES: usize = 8;
                let (mut sum, mut sq) = ([0 as $t; LANES], [0 as $t; LANES]);
                let mut lanes = block.chunks_exact(LANES);
                for chunk in &mut lanes {
                    for i in 0..LANES {
                        sum[i] += chunk[i];
                        sq[i] += chunk[i] * chunk[i];
                    }
                }
                for (i, &v) in lanes.remainder().iter().enumerate() {
                    sum[i] += v;
                    sq[i] += v * v;
                }
                (sum.iter().map(|&v| v as f64).sum(), sq.iter().map(|&v| v as f64).sum())
            }

            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                $scratch.with(|cell| {
                    let mut buffer = cell.borrow_mut();
                    if buffer.len() < len {
                        buffer.resize(len, 0.0);
                    }
                    f(&mut buffer[..len])
                })
            }
        }
    };
}
element!(f32, SCRATCH_F32);
element!(f64, SCRATCH_F64);

/// Channel-major `x [C, B, H, W]` to `[C*9, B*H*W]`: row `c*9 + 3*ky + kx`, column
/// `(b*H + y)*W + x` holds `x[c, b, y + ky - 1, x + kx - 1]`, zero outside the image.
/// `out` holds `C*9*B*H*W` elements.
fn unfold_into<T: Element>(x: &[T], (channels, batch, h, w): (usize, usize, usize, usize), out: &mut [T]) {
    let plane = h * w;
    let columns = batch * plane;
    out.fill(T::from(0.0));
    for c in 0..channels {
        for b in 0..batch {
            let src = &x[(c * batch + b) * plane..(c * batch + b + 1) * plane];
            for k in 0..9 {
                let (ky, kx) = (k / 3, k % 3);
                let row = (c * 9 + k) * columns + b * plane;
                let row = &mut out[row..row + plane];
                for y in 0..h {
                    let sy = y as isize + ky as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        continue;
                    }
                    let src_row = &src[sy as usize * w..(sy as usize + 1) * w];
                    let dst = &mut row[y * w..(y + 1) * w];
                    match kx {
                        0 => dst[1..].copy_from_slice(&src_row[..w - 1]),
                        1 => dst.copy_from_slice(src_row),
                        _ => dst[..w - 1].copy_from_slice(&src_row[1..]),
                    }
                }
            }
        }
    }
}

/// The adjoint of [`unfold_into`]: adds each column entry back into the pixel it came from, into the
/// channel-major `dx [C, B, H, W]`.
fn fold_into<T: Element>(columns: &[T], (channels, batch, h, w): (usize, usize, usize, usize), dx: &mut [T]) {
    let plane = h * w;
    let width = batch * plane;
    for c in 0..channels {
        for b in 0..batch {
            let dst = &mut dx[(c * batch + b) * plane..(c * batch + b + 1) * plane];
            for k in 0..9 {
                let (ky, kx) = (k / 3, k % 3);
                let row = (c * 9 + k) * width + b * plane;
                let row = &columns[row..row + plane];
                for y in 0..h {
                    let sy = y as isize + ky as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        continue;
                    }
                    let target = &mut dst[sy as usize * w..(sy as usize + 1) * w];
                    let src = &row[y * w..(y + 1) * w];
                    let (t, s) = match kx {
                        0 => (&mut target[..w - 1], &src[1..]),
                        1 => (&mut target[..], src),
                        _ => (&mut target[1..], &src[..w - 1]),
                    };
                    for (a, &b) in t.iter_mut().zip(s) {
                        *a += b;
                    }
                }
            }
        }
    }
}

fn conv_forward<T: Element>(x: &[T], dims: (usize, usize, usize, usize), weight: &[T], bias: &[T]) -> Vec<T> {
    let (c, b, h, w) = dims;
    let (o, k, n) = (bias.len(), c * 9, b * h * w);
    let mut out = Vec::with_capacity(o * n);
    for &value in bias {
        out.extend(std::iter::repeat_n(value, n));
    }
    T::with_scratch(k * n, |columns| {
        unfold_into(x, dims, columns);
        matmul_into(&mut out, (o, n, k), true, weight, (k, 1), columns, (n, 1));
    });
    out
}

fn conv_backward<T: Element>(x: &[T], dims: (usize, usize, usize, usize), weight: &[T], dy: &[T]) -> Vec<T> {
    let (c, b, h, w) = dims;
    let (k, n) = (c * 9, b * h * w);
    let o = weight.len() / k;
    let total = c * b * h * w;
    let mut out = vec![T::from(0.0); total + o * k + o];
    let (dx, rest) = out.split_at_mut(total);
    let (dweight, dbias) = rest.split_at_mut(o * k);
    T::with_scratch(k * n, |columns| {
        unfold_into(x, dims, columns);
        // dweight [O, K] = dy [O, N] x columns^T [N, K]
        matmul_into(dweight, (o, k, n), false, dy, (n, 1), columns, (1, n));
        // dcolumns [K, N] = weight^T [K, O] x dy [O, N], in the columns' buffer
        matmul_into(columns, (k, n, o), false, weight, (1, k), dy, (n, 1));
        fold_into(columns, dims, dx);
    });
    for (db, row) in dbias.iter_mut().zip(dy.chunks_exact(n)) {
        for &v in row {
            *db += v;
        }
    }
    out
}

/// Splits a backward kernel's packed output `[d arg1 | d arg2 | d arg3]` into the three
/// arguments' gradients, each shaped like its argument.
fn unpack_gradients(all: &Tensor, args: [&Tensor; 3]) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let mut start = 0;
    let mut next = |arg: &Tensor| -> Result<Option<Tensor>> {
        let n = arg.elem_count();
        let grad = all.narrow(0, start, n)?.reshape(arg.shape())?;
        start += n;
        Ok(Some(grad))
    };
    Ok((next(args[0])?, next(args[1])?, next(args[2])?))
}

/// The body of a three-argument kernel's `cpu_fwd` for F32 and F64 alike: binds the three
/// contiguous argument slices to `$a`, `$b`, `$c` and wraps `$body` (a `Vec` of the same
/// element type) with `$shape`.
macro_rules! ternary_kernel {
    ($what:expr, $shape:expr, ($s1:expr, $l1:expr), ($s2:expr, $l2:expr), ($s3:expr, $l3:expr), |$a:ident, $b:ident, $c:ident| $body:expr) => {
        match ($s1, $s2, $s3) {
            (CpuStorage::F32(x), CpuStorage::F32(y), CpuStorage::F32(z)) => {
                let ($a, $b, $c) = (contiguous(x, $l1, $what)?, contiguous(y, $l2, $what)?, contiguous(z, $l3, $what)?);
                Ok((CpuStorage::F32($body), $shape))
            }
            (CpuStorage::F64(x), CpuStorage::F64(y), CpuStorage::F64(z)) => {
                let ($a, $b, $c) = (contiguous(x, $l1, $what)?, contiguous(y, $l2, $what)?, contiguous(z, $l3, $what)?);
                Ok((CpuStorage::F64($body), $shape))
            }
            _ => candle_core::bail!("{} supports F32 and F64, all arguments alike", $what),
        }
    };
}

impl CustomOp3 for Conv3x3 {
    fn name(&self) -> &'static str {
        "conv-3x3"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.shape().dims4()?;
        let shape = Shape::from((l3.shape().elem_count(), dims.1, dims.2, dims.3));
        let what = "conv3x3";
        ternary_kernel!(what, shape, (s1, l1), (s2, l2), (s3, l3), |x, w, bias| conv_forward(x, dims, w, bias))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let all = x.apply_op3_no_bwd(weight, &grad.contiguous()?, &Conv3x3Backward)?;
        unpack_gradients(&all, [x, weight, bias])
    }
}

impl CustomOp3 for Conv3x3Backward {
    fn name(&self) -> &'static str {
        "conv-3x3-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.shape().dims4()?;
        let n = l1.shape().elem_count() + l2.shape().elem_count() + l2.shape().dims()[0];
        let what = "conv3x3 backward";
        ternary_kernel!(what, Shape::from(n), (s1, l1), (s2, l2), (s3, l3), |x, w, g| conv_backward(x, dims, w, g))
    }
}

/// One training-mode encoder block in one graph node, on channel-major activations: the 3x3
/// convolution (as [`conv3x3`]) of `x [C, B, H, W]` to `z [O, B, H, W]`, then batch
/// normalisation with the batch's statistics (per channel, mean and biased variance over
/// `(B, H, W)`), ReLU and 2x2 max pooling to `[O, B, H/2, W/2]`. The gradient is that of the
/// layers in a row: the window's gradient split evenly among its maxima (see [`max_pool2x2`]),
/// ReLU's passed where its input is `>= 0` (as candle's), batch norm's in closed form, the
/// convolution's as two GEMMs and a fold. The pre-activation `z` is kept by the op for its
/// backward and never enters candle's graph (whose backward would zero-fill and accumulate a
/// gradient buffer of its size). Returns the output and the batch `[O]` mean and biased
/// variance of `z` (detached), for the running statistics.
pub fn conv_block_train(
    x: &Tensor,
    conv_weight: &Tensor,
    conv_bias: &Tensor,
    bn_weight: &Tensor,
    bn_bias: &Tensor,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (_, _, h, w) = x.dims4()?;
    let o = check_block("conv_block_train", x, conv_weight, conv_bias, bn_weight, bn_bias)?;
    if h % 2 != 0 || w % 2 != 0 {
        candle_core::bail!("conv_block_train needs even height and width, got {h}x{w}");
    }
    let conv_params = Tensor::cat(&[&conv_weight.flatten_all()?, conv_bias], 0)?; // [O*C*9 | O]
    let bn_params = Tensor::cat(&[bn_weight, bn_bias], 0)?; // [O | O]
    let saved = Arc::new(Mutex::new(None));
    let op = ConvBlockTrain { eps, saved: saved.clone() };
    let y = x.contiguous()?.apply_op3(&conv_params, &bn_params, op)?;
    let moments = match saved.lock().map_err(|_| candle_core::Error::Msg("conv_block_train: poisoned".into()))?.as_ref()
    {
        Some(Saved::F32 { moments, .. }) => Tensor::from_slice(moments, (2, o), x.device())?,
        Some(Saved::F64 { moments, .. }) => Tensor::from_slice(moments, (2, o), x.device())?,
        None => candle_core::bail!("conv_block_train: the forward kept nothing"),
    };
    Ok((y, moments.get(0)?, moments.get(1)?))
}

/// What a block's forward keeps for its backward: the pre-activation `z`, the batch moments
/// `[mean (O) | var (O)]` and the batch-norm parameters `[weight (O) | bias (O)]`.
enum Saved {
    F32 { z: Vec<f32>, moments: Vec<f32>, bn_params: Vec<f32> },
    F64 { z: Vec<f64>, moments: Vec<f64>, bn_params: Vec<f64> },
}

type SavedSlot = Arc<Mutex<Option<Saved>>>;

/// `(x, [conv weight | conv bias], [bn weight | bn bias])` to the pooled output.
struct ConvBlockTrain {
    eps: f64,
    saved: SavedSlot,
}
/// `(x, [conv weight | conv bias], dout)` to `[dx | dconv weight | dconv bias | dbn weight | dbn bias]`.
struct ConvBlockTrainBackward {
    eps: f64,
    saved: SavedSlot,
}

fn conv_block_forward<T: Element>(
    x: &[T],
    dims: (usize, usize, usize, usize),
    conv_params: &[T],
    bn_params: &[T],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (c, b, h, w) = dims;
    let o = bn_params.len() / 2;
    let (weight, bias) = conv_params.split_at(o * c * 9);
    let z = conv_forward(x, dims, weight, bias);
    let m = channel_moments(&z, o);
    let moments: Vec<T> = m.iter().map(|p| T::from_f64(p.0)).chain(m.iter().map(|p| T::from_f64(p.1))).collect();
    let y = bn_relu_pool_forward(&z, (o, b, h, w), bn_params, &moments, eps);
    (y, z, moments)
}

fn conv_block_backward<T: Element>(
    x: &[T],
    dims: (usize, usize, usize, usize),
    conv_params: &[T],
    dout: &[T],
    (z, moments, bn_params): (&[T], &[T], &[T]),
    eps: f64,
) -> Vec<T> {
    let (c, b, h, w) = dims;
    let o = bn_params.len() / 2;
    let z_dims = (o, b, h, w);
    let params_and_moments: Vec<T> = bn_params.iter().chain(moments).copied().collect();
    let mut dz = bn_relu_pool_backward(z, z_dims, &params_and_moments, dout, eps);
    let dbn = dz.split_off(z.len());
    let mut out = conv_backward(x, dims, &conv_params[..o * c * 9], &dz);
    out.extend(dbn);
    out
}

impl CustomOp3 for ConvBlockTrain {
    fn name(&self) -> &'static str {
        "conv-block-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.shape().dims4()?;
        let o = l3.shape().elem_count() / 2;
        let shape = Shape::from((o, dims.1, dims.2 / 2, dims.3 / 2));
        let what = "conv_block_train";
        let mut slot = self.saved.lock().map_err(|_| candle_core::Error::Msg(format!("{what}: poisoned")))?;
        match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(cp), CpuStorage::F32(bp)) => {
                let bn_params = contiguous(bp, l3, what)?.to_vec();
                let (y, z, moments) =
                    conv_block_forward(contiguous(x, l1, what)?, dims, contiguous(cp, l2, what)?, &bn_params, self.eps);
                *slot = Some(Saved::F32 { z, moments, bn_params });
                Ok((CpuStorage::F32(y), shape))
            }
            (CpuStorage::F64(x), CpuStorage::F64(cp), CpuStorage::F64(bp)) => {
                let bn_params = contiguous(bp, l3, what)?.to_vec();
                let (y, z, moments) =
                    conv_block_forward(contiguous(x, l1, what)?, dims, contiguous(cp, l2, what)?, &bn_params, self.eps);
                *slot = Some(Saved::F64 { z, moments, bn_params });
                Ok((CpuStorage::F64(y), shape))
            }
            _ => candle_core::bail!("{what} supports F32 and F64, all arguments alike"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        conv_params: &Tensor,
        bn_params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let backward = ConvBlockTrainBackward { eps: self.eps, saved: self.saved.clone() };
        let all = x.apply_op3_no_bwd(&conv_params.detach(), &grad.contiguous()?, &backward)?;
        unpack_gradients(&all, [x, conv_params, bn_params])
    }
}

impl CustomOp3 for ConvBlockTrainBackward {
    fn name(&self) -> &'static str {
        "conv-block-train-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.shape().dims4()?;
        let what = "conv_block_train backward";
        let slot = self.saved.lock().map_err(|_| candle_core::Error::Msg(format!("{what}: poisoned")))?;
        let out = match (s1, s2, s3, slot.as_ref()) {
            (
                CpuStorage::F32(x),
                CpuStorage::F32(cp),
                CpuStorage::F32(g),
                Some(Saved::F32 { z, moments, bn_params }),
            ) => CpuStorage::F32(conv_block_backward(
                contiguous(x, l1, what)?,
                dims,
                contiguous(cp, l2, what)?,
                contiguous(g, l3, what)?,
                (z, moments, bn_params),
                self.eps,
            )),
            (
                CpuStorage::F64(x),
                CpuStorage::F64(cp),
                CpuStorage::F64(g),
                Some(Saved::F64 { z, moments, bn_params }),
            ) => CpuStorage::F64(conv_block_backward(
                contiguous(x, l1, what)?,
                dims,
                contiguous(cp, l2, what)?,
                contiguous(g, l3, what)?,
                (z, moments, bn_params),
                self.eps,
            )),
            _ => candle_core::bail!("{what}: F32 or F64 arguments alike, after a forward of the same type"),
        };
        let n = match &out {
            CpuStorage::F32(v) => v.len(),
            CpuStorage::F64(v) => v.len(),
            _ => 0,
        };
        Ok((out, Shape::from(n)))
    }
}

/// Mean and biased variance, in f64, of each of the equal-length `channels` of `data`.
fn channel_moments<T: Element>(data: &[T], channels: usize) -> Vec<(f64, f64)> {
    const BLOCK: usize = 1024;
    let inner = data.len() / channels.max(1);
    data.chunks_exact(inner.max(1))
        .take(channels)
        .map(|channel| {
            let (mut sum, mut sq) = (0.0, 0.0);
            for block in channel.chunks(BLOCK) {
                let (s, q) = T::sum_and_squares(block);
                sum += s;
                sq += q;
            }
            let mean = sum / inner as f64;
            (mean, (sq / inner as f64 - mean * mean).max(0.0))
        })
        .collect()
}

/// The flat offsets of the four pixels of window `(y, x)` of an `h x w` plane starting at `base`.
fn window(base: usize, w: usize, y: usize, x: usize) -> [usize; 4] {
    let top = base + 2 * y * w + 2 * x;
    [top, top + 1, top + w, top + w + 1]
}

/// One channel's batch norm with the batch's statistics: `y = z * scale + shift`.
struct ChannelAffine {
    mean: f64,
    inv_std: f64,
    scale: f64,
    shift: f64,
}

impl ChannelAffine {
    fn new(weight: f64, bias: f64, mean: f64, var: f64, eps: f64) -> ChannelAffine {
        let inv_std = 1.0 / (var + eps).sqrt();
        let scale = weight * inv_std;
        ChannelAffine { mean, inv_std, scale, shift: bias - mean * scale }
    }
}

/// Per channel, from `[weight | bias]` and `[mean | var]`.
fn channel_affines<T: Element>(params: &[T], moments: &[T], channels: usize, eps: f64) -> Vec<ChannelAffine> {
    (0..channels)
        .map(|c| {
            let at = |v: &[T], i: usize| -> f64 { v[i].into() };
            ChannelAffine::new(at(params, c), at(params, channels + c), at(moments, c), at(moments, channels + c), eps)
        })
        .collect()
}

fn bn_relu_pool_forward<T: Element>(
    z: &[T],
    (channels, batch, h, w): (usize, usize, usize, usize),
    params: &[T],
    moments: &[T],
    eps: f64,
) -> Vec<T> {
    let zero = T::from(0.0);
    let max = |a: T, b: T| if b > a { b } else { a };
    let (oh, ow) = (h / 2, w / 2);
    let mut out = Vec::with_capacity(channels * batch * oh * ow);
    for (c, affine) in channel_affines(params, moments, channels, eps).iter().enumerate() {
        let (scale, shift) = (T::from_f64(affine.scale), T::from_f64(affine.shift));
        for b in 0..batch {
            let base = (c * batch + b) * h * w;
            for y in 0..oh {
                for x in 0..ow {
                    let m = window(base, w, y, x).iter().fold(zero, |m, &i| max(m, z[i] * scale + shift));
                    out.push(m);
                }
            }
        }
    }
    out
}

fn bn_relu_pool_backward<T: Element>(
    z: &[T],
    (channels, batch, h, w): (usize, usize, usize, usize),
    params_and_moments: &[T],
    dout: &[T],
    eps: f64,
) -> Vec<T> {
    let (params, moments) = params_and_moments.split_at(2 * channels);
    let zero = T::from(0.0);
    let (oh, ow) = (h / 2, w / 2);
    let inner = batch * h * w;
    let total = channels * inner;
    let mut out = vec![zero; total + 2 * channels];
    let mut dy = vec![zero; inner];
    for (c, affine) in channel_affines(params, moments, channels, eps).iter().enumerate() {
        let (scale, shift) = (T::from_f64(affine.scale), T::from_f64(affine.shift));
        let zc = &z[c * inner..(c + 1) * inner];
        dy.fill(zero);
        // The pooling and ReLU gradient dy, and its sums for the batch-norm gradient.
        let (mut sum_g, mut sum_gz) = (0.0f64, 0.0f64);
        for b in 0..batch {
            for y in 0..oh {
                for x in 0..ow {
                    let at = window(b * h * w, w, y, x);
                    let pre = at.map(|i| zc[i] * scale + shift);
                    let post = pre.map(|v| if v > zero { v } else { zero });
                    let m = post.iter().fold(zero, |m, &v| if v > m { v } else { m });
                    let ties = post.iter().filter(|&&v| v == m).count();
                    let g: f64 = dout[((c * batch + b) * oh + y) * ow + x].into() / ties as f64;
                    for k in 0..4 {
                        if post[k] == m && pre[k] >= zero {
                            dy[at[k]] = T::from_f64(g);
                            sum_g += g;
                            sum_gz += g * zc[at[k]].into();
                        }
                    }
                }
            }
        }
        // dz = scale * (dy - dbias / n - xhat * dweight / n), xhat = (z - mean) * inv_std,
        // as one affine map of (dy, z).
        let n = inner as f64;
        let dbias = sum_g;
        let dweight = affine.inv_std * (sum_gz - affine.mean * sum_g);
        let along_z = -affine.scale * dweight * affine.inv_std / n;
        let constant = -affine.scale * dbias / n - along_z * affine.mean;
        let (a, bz, k) = (scale, T::from_f64(along_z), T::from_f64(constant));
        for ((o, &g), &v) in out[c * inner..(c + 1) * inner].iter_mut().zip(&dy).zip(zc) {
            *o = a * g + bz * v + k;
        }
        out[total + c] = T::from_f64(dweight);
        out[total + channels + c] = T::from_f64(dbias);
    }
    out
}

/// The encoder's operations in plain candle ops, whose backward candle can differentiate again
/// (the second-order all-parameter step, [`crate::learner::AllParameterStep::first_order`]).
/// The custom ops above compute their gradients outside candle's graph, so a gradient through
/// them is a constant; these compute the same values and gradients, slower and with more
/// memory, but every gradient they give is itself a graph of differentiable ops.
pub mod plain {
    use candle_core::{Result, Tensor};

    /// [`super::conv3x3`] as nine shifted views of the zero-padded input, stacked into the
    /// unfolded columns `[C*9, B*H*W]`, and one matrix product: `x [C, B, H, W]`,
    /// `weight [O, C, 3, 3]`, `bias [O]` to `[O, B, H, W]`.
    pub fn conv3x3(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (c, b, h, w) = x.dims4()?;
        let o = super::check_conv3x3("plain conv3x3", x, weight, bias)?;
        let padded = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
        let mut taps = Vec::with_capacity(9);
        for dy in 0..3 {
            for dx in 0..3 {
                taps.push(padded.narrow(2, dy, h)?.narrow(3, dx, w)?);
            }
        }
        // [C, 9, B, H, W]: row c * 9 + 3 dy + dx, the weight's own order.
        let columns = Tensor::stack(&taps, 1)?.reshape((c * 9, b * h * w))?;
        let z = weight.reshape((o, c * 9))?.matmul(&columns)?.broadcast_add(&bias.reshape((o, 1))?)?;
        z.reshape((o, b, h, w))
    }

    /// [`super::max_pool2x2`] on `[A, B, H, W]` (H, W even): each window's maximum, with its
    /// gradient split evenly among the window's maxima (the tie shares are constants of the
    /// graph, so the second derivative is 0, as it is for the maximum).
    pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
        let (a, b, h, w) = x.dims4()?;
        if h % 2 != 0 || w % 2 != 0 {
            candle_core::bail!("plain max_pool2x2 needs even height and width, got {h}x{w}");
        }
        let windows = x.contiguous()?.reshape((a * b * h / 2, 2, w / 2, 2))?;
        let maximum = windows.max_keepdim(3)?.max_keepdim(1)?;
        let ties = windows.broadcast_eq(&maximum)?.to_dtype(x.dtype())?;
        let shares = ties.broadcast_div(&ties.sum_keepdim(3)?.sum_keepdim(1)?)?;
        (windows * shares)?.sum_keepdim(3)?.sum_keepdim(1)?.reshape((a, b, h / 2, w / 2))
    }

    /// [`super::conv_block_train`]: the convolution, batch normalisation on the batch's
    /// statistics, ReLU (gradient passed where its input is `>= 0`, as candle's) and pooling, on
    /// `x [C, B, H, W]` to `[O, B, H/2, W/2]`, with the batch `[O]` mean and biased variance of
    /// the pre-activation (detached).
    pub fn conv_block_train(
        x: &Tensor,
        conv_weight: &Tensor,
        conv_bias: &Tensor,
        bn_weight: &Tensor,
        bn_bias: &Tensor,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        super::check_block("plain conv_block_train", x, conv_weight, conv_bias, bn_weight, bn_bias)?;
        let (y, mean, var) = batch_norm_train(&conv3x3(x, conv_weight, conv_bias)?, bn_weight, bn_bias, eps)?;
        Ok((max_pool2x2(&y.relu()?)?, mean, var))
    }

    /// Training-mode batch normalisation of channel-major `z [O, B, H, W]` in plain ops: per
    /// channel, the batch's mean and biased variance over `(B, H, W)`, then `bn_weight` and
    /// `bn_bias`. Returns the normalised `[O, B, H, W]` and the `[O]` mean and variance
    /// (detached), for the running statistics.
    pub fn batch_norm_train(
        z: &Tensor,
        bn_weight: &Tensor,
        bn_bias: &Tensor,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (o, b, h, w) = z.dims4()?;
        let flat = z.reshape((o, b * h * w))?;
        let mean = flat.mean_keepdim(1)?;
        let centred = flat.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(1)?;
        let normalised = centred.broadcast_div(&(&var + eps)?.sqrt()?)?;
        let y = normalised.broadcast_mul(&bn_weight.reshape((o, 1))?)?.broadcast_add(&bn_bias.reshape((o, 1))?)?;
        Ok((y.reshape((o, b, h, w))?, mean.squeeze(1)?.detach(), var.squeeze(1)?.detach()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn forward_is_the_window_maximum_and_ties_share_the_gradient() {
        let d = Device::Cpu;
        #[rustfmt::skip]
        let x = Var::from_vec(vec![
            1f32, 5., 2., 2.,
            3., 4., 2., 2.,
            0., 0., 9., 1.,
            0., 7., 1., 1.,
        ], (1, 1, 4, 4), &d).unwrap();
        let y = max_pool2x2(x.as_tensor()).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![5., 2., 7., 9.]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        let g = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        #[rustfmt::skip]
        assert_eq!(g, vec![
            0., 1., 0.25, 0.25,
            0., 0., 0.25, 0.25,
            0., 0., 1., 0.,
            0., 1., 0., 0.,
        ]);
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
    }

    /// Channel-major `[C, B, H, W]` to candle's `[B, C, H, W]` and back (the same transpose).
    fn swap(x: &Tensor) -> Tensor {
        x.transpose(0, 1).unwrap().contiguous().unwrap()
    }

    /// The unfold convolution on channel-major input equals candle's convolution on the same
    /// batch, and so do its input, weight and bias gradients.
    #[test]
    fn conv3x3_matches_candle() {
        let d = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 6, 5), &d).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 2, 3, 3), &d).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f64, 1.0, 4, &d).unwrap()).unwrap();
        let r = Tensor::randn(0f64, 1.0, (4, 3, 6, 5), &d).unwrap();
        let ours = conv3x3(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap();
        let theirs = swap(
            &swap(x.as_tensor())
                .conv2d(w.as_tensor(), 1, 1, 1, 1)
                .unwrap()
                .broadcast_add(&b.as_tensor().reshape((1, 4, 1, 1)).unwrap())
                .unwrap(),
        );
        assert!(max_diff(&ours, &theirs) < 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &w, &b] {
            assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-10);
        }
    }

    #[test]
    fn conv3x3_runs_in_f32_and_names_a_misfit_weight() {
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 4, 4), &d).unwrap();
        let w = Tensor::randn(0f32, 1.0, (5, 2, 3, 3), &d).unwrap();
        let b = Tensor::zeros(5, candle_core::DType::F32, &d).unwrap();
        let ours = conv3x3(&x, &w, &b).unwrap();
        let theirs = swap(&swap(&x).conv2d(&w, 1, 1, 1, 1).unwrap());
        assert!(
            max_diff(
                &ours.to_dtype(candle_core::DType::F64).unwrap(),
                &theirs.to_dtype(candle_core::DType::F64).unwrap()
            ) < 1e-4
        );
        let wrong = Tensor::zeros((5, 3, 3, 3), candle_core::DType::F32, &d).unwrap();
        let err = conv3x3(&x, &wrong, &b).unwrap_err().to_string();
        assert!(err.contains("do not fit 2 input channels"), "{err}");
    }

    /// A training block's inputs `[x, conv weight, conv bias, bn weight, bn bias]` (F64, 2 input
    /// channels, 3 output channels, batch 4 of 4x6 images; one image is blank, so that pooling
    /// windows tie, and the batch-norm parameters make pre-activations of both signs) and a
    /// random weighting `[3, 4, 2, 3]` of the block's output.
    fn block_case() -> ([Var; 5], Tensor) {
        use candle_core::DType;
        let d = Device::Cpu;
        let noise = Tensor::randn(0.5f64, 2.0, (2, 3, 4, 6), &d).unwrap();
        let blank = Tensor::zeros((2, 1, 4, 6), DType::F64, &d).unwrap();
        let x = Var::from_tensor(&Tensor::cat(&[&noise, &blank], 1).unwrap()).unwrap();
        let cw = Var::from_tensor(&Tensor::randn(0f64, 0.5, (3, 2, 3, 3), &d).unwrap()).unwrap();
        let cb = Var::from_tensor(&Tensor::new(&[0.2f64, -0.1, 0.05], &d).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::new(&[1.5f64, 0.8, 1.1], &d).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[0.1f64, -0.3, 0.0], &d).unwrap()).unwrap();
        let r = Tensor::randn(0f64, 1.0, (3, 4, 2, 3), &d).unwrap();
        ([x, cw, cb, w, b], r)
    }

    /// The fused block equals candle's convolution, candle-nn's training-mode batch norm, candle's
    /// ReLU and the tie-correct pooling in a row, and so do its moments and all five gradients;
    /// one image of the batch is blank, so that pooling windows tie, and the batch-norm
    /// parameters make pre-activations of both signs.
    #[test]
    fn conv_block_train_matches_the_four_layers() {
        use candle_core::{DType, ModuleT};
        let d = Device::Cpu;
        let ([x, cw, cb, w, b], r) = block_case();
        let (ours, mean, var) =
            conv_block_train(x.as_tensor(), cw.as_tensor(), cb.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)
                .unwrap();
        let z = swap(x.as_tensor())
            .conv2d(cw.as_tensor(), 1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&cb.as_tensor().reshape((1, 3, 1, 1)).unwrap())
            .unwrap();
        let stats = (Tensor::zeros(3, DType::F64, &d).unwrap(), Tensor::ones(3, DType::F64, &d).unwrap());
        let bn =
            candle_nn::BatchNorm::new(3, stats.0, stats.1, w.as_tensor().clone(), b.as_tensor().clone(), 1e-5).unwrap();
        let theirs = swap(&max_pool2x2(&bn.forward_t(&z, true).unwrap().relu().unwrap()).unwrap());
        assert!(max_diff(&ours, &theirs) < 1e-10);
        let flat = swap(&z).flatten_from(1).unwrap();
        assert!(max_diff(&mean, &flat.mean(1).unwrap()) < 1e-12);
        assert!(max_diff(&var, &flat.var(1).unwrap().affine(95.0 / 96.0, 0.0).unwrap()) < 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &cw, &cb, &w, &b] {
            assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-9);
        }
    }

    #[test]
    fn conv_block_train_names_a_misfit_parameter() {
        let d = Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &d).unwrap();
        let x = zeros(&[2, 1, 4, 4]);
        let err = conv_block_train(&x, &zeros(&[3, 2, 3, 3]), &zeros(&[3]), &zeros(&[4]), &zeros(&[3]), 1e-5)
            .unwrap_err()
            .to_string();
        assert!(err.contains("3 channels"), "{err}");
        let odd = zeros(&[2, 1, 5, 4]);
        let err = conv_block_train(&odd, &zeros(&[3, 2, 3, 3]), &zeros(&[3]), &zeros(&[3]), &zeros(&[3]), 1e-5)
            .unwrap_err()
            .to_string();
        assert!(err.contains("even height and width"), "{err}");
    }

    #[test]
    fn works_on_non_contiguous_input_and_f64() {
        let d = Device::Cpu;
        let x = Tensor::arange(0f64, 32., &d).unwrap().reshape((1, 2, 4, 4)).unwrap().transpose(2, 3).unwrap();
        let y = max_pool2x2(&x).unwrap();
        let reference = x.contiguous().unwrap().max_pool2d(2).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
            reference.flatten_all().unwrap().to_vec1::<f64>().unwrap()
        );
    }
    /// The plain-op forms give the custom ops' values, moments and gradients (ties included: one
    /// input image is blank), and their gradients are differentiable again: the gradient of
    /// `<grad, r2>` along a direction equals central differences of `<grad, r2>`.
    #[test]
    fn plain_forms_match_the_kernels_and_differentiate_twice() {
        let d = Device::Cpu;
        let ([x, cw, cb, w, b], r) = block_case();
        let args = [&x, &cw, &cb, &w, &b].map(|v| v.as_tensor().clone());
        let fused = conv_block_train(&args[0], &args[1], &args[2], &args[3], &args[4], 1e-5).unwrap();
        let ours = plain::conv_block_train(&args[0], &args[1], &args[2], &args[3], &args[4], 1e-5).unwrap();
        assert!(max_diff(&ours.0, &fused.0) < 1e-10);
        assert!(max_diff(&ours.1, &fused.1) < 1e-12);
        assert!(max_diff(&ours.2, &fused.2) < 1e-12);
        let g1 = (&ours.0 * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&fused.0 * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &cw, &cb, &w, &b] {
            assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-9);
        }
        let conv = plain::conv3x3(&args[0], &args[1], &args[2]).unwrap();
        assert!(max_diff(&conv, &conv3x3(&args[0], &args[1], &args[2]).unwrap()) < 1e-12);
        let pooled = plain::max_pool2x2(&args[0]).unwrap();
        assert!(max_diff(&pooled, &max_pool2x2(&args[0]).unwrap()) < 1e-15);

        // Second order needs candle to keep the gradients' graphs (the variable is read once per
        // thread, so on a thread of our own).
        crate::learner::keep_gradient_graphs();
        std::thread::spawn(move || {
            let r2 = Tensor::randn(0f64, 1.0, (3, 2, 3, 3), &d).unwrap();
            let direction = Tensor::randn(0f64, 1.0, (3, 2, 3, 3), &d).unwrap();
            // h(cw) = <d loss / d cw, r2>, loss = <block(x; cw), r>.
            let h = |cw: &Tensor| -> Tensor {
                let (y, _, _) = plain::conv_block_train(&args[0], cw, &args[2], &args[3], &args[4], 1e-5).unwrap();
                let grads = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                (grads.get(cw).unwrap() * &r2).unwrap().sum_all().unwrap()
            };
            let analytic = {
                let grads = h(cw.as_tensor()).backward().unwrap();
                (grads.get(cw.as_tensor()).expect("a second derivative") * &direction)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let at = |s: f64| {
                let moved = Var::from_tensor(&(cw.as_tensor() + (&direction * s).unwrap()).unwrap()).unwrap();
                h(moved.as_tensor()).to_scalar::<f64>().unwrap()
            };
            let eps = 1e-5;
            let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!((analytic - numeric).abs() < 1e-5 * analytic.abs().max(1.0), "{analytic} vs {numeric}");
            assert!(analytic.abs() > 1e-3, "a vanishing second derivative proves nothing");
        })
        .join()
        .unwrap();
    }
}
