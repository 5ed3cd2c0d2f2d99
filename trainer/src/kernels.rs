//! CPU kernels that candle lacks or gets wrong, as custom ops (F32 and F64).
//!
//! - [`conv3x3`]: a 3x3 convolution with padding 1 as `unfold` (im2col) followed by one
//!   batched matrix product; its backward is two matrix products and a `fold`. candle's own
//!   convolution backward runs a direct transposed convolution that dominated training time.
//! - [`max_pool2x2`]: 2x2 max pooling with a gradient that is right also at ties.
//! - [`batch_norm_train`]: training-mode batch normalisation in one pass each way, with its
//!   closed-form backward (candle-nn's is a chain of broadcasts and strided reductions).
//!
//! Max pooling: candle's `max_pool2d` backward scales the gradient by the fraction of tied maxima (a quarter of
//! the right value for a unique maximum), and `max` over a dimension hands the full gradient to
//! every tied element. Ties are common here: the black background makes whole windows equal. This
//! op splits each window's gradient evenly among its maxima (a proper subgradient that sums to
//! one per window), in one pass forward and one backward.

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

/// 3x3 convolution, stride 1, zero padding 1: `x [B, C, H, W]`, `weight [O, C, 3, 3]`,
/// `bias [O]` to `[B, O, H, W]`, as `weight [O, C*9] x unfold(x) [C*9, B*H*W]`: one plain matrix
/// product (no broadcast batch, whose backward would need a slow strided reduction).
pub fn conv3x3(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let o = weight.dim(0)?;
    let columns = x.contiguous()?.apply_op1(Unfold)?;
    let out = weight.reshape((o, c * 9))?.matmul(&columns)?; // [O, B*H*W]
    let out = match bias {
        Some(bias) => out.broadcast_add(&bias.reshape((o, 1))?)?,
        None => out,
    };
    out.reshape((o, b, h, w))?.transpose(0, 1)
}

/// `[B, C, H, W]` to `[C*9, B*H*W]`: row `c*9 + 3*ky + kx`, column `(b*H + y)*W + x` holds
/// `x[b, c, y + ky - 1, x + kx - 1]`, zero outside the image.
struct Unfold;
/// The adjoint of [`Unfold`]: sums each column entry back into the pixel it came from.
struct Fold {
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
}

macro_rules! unfold {
    ($data:expr, $layout:expr, $t:ty) => {{
        let (batch, channels, h, w) = $layout.shape().dims4()?;
        let (_, _, _, start, plane) = dims($layout)?;
        let data = &$data[start..start + batch * channels * plane];
        let columns = batch * plane;
        let mut out: Vec<$t> = vec![0 as $t; channels * 9 * columns];
        for b in 0..batch {
            for c in 0..channels {
                let src = &data[(b * channels + c) * plane..(b * channels + c + 1) * plane];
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
        out
    }};
}

macro_rules! fold {
    ($data:expr, $layout:expr, $op:expr, $t:ty) => {{
        let Fold { batch, channels, height: h, width: w } = *$op;
        let plane = h * w;
        let columns = batch * plane;
        let (start, _) = $layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("fold: input must be contiguous".into()))?;
        let data = &$data[start..start + channels * 9 * columns];
        let mut out: Vec<$t> = vec![0 as $t; batch * channels * plane];
        for b in 0..batch {
            for c in 0..channels {
                let dst = &mut out[(b * channels + c) * plane..(b * channels + c + 1) * plane];
                for k in 0..9 {
                    let (ky, kx) = (k / 3, k % 3);
                    let row = (c * 9 + k) * columns + b * plane;
                    let row = &data[row..row + plane];
                    for y in 0..h {
                        let sy = y as isize + ky as isize - 1;
                        if sy < 0 || sy >= h as isize {
                            continue;
                        }
                        let target = &mut dst[sy as usize * w..(sy as usize + 1) * w];
                        let src = &row[y * w..(y + 1) * w];
                        let (t, s) = match kx {
                            0 => (&mut target[..w - 1], &src[1..]),
                            1 => (&mut target[..], &src[..]),
                            _ => (&mut target[1..], &src[..w - 1]),
                        };
                        for (a, b) in t.iter_mut().zip(s) {
                            *a += *b;
                        }
                    }
                }
            }
        }
        out
    }};
}

impl CustomOp1 for Unfold {
    fn name(&self) -> &'static str {
        "unfold-3x3"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = layout.shape().dims4()?;
        let shape = Shape::from((c * 9, b * h * w));
        match storage {
            CpuStorage::F32(d) => Ok((CpuStorage::F32(unfold!(d, layout, f32)), shape)),
            CpuStorage::F64(d) => Ok((CpuStorage::F64(unfold!(d, layout, f64)), shape)),
            _ => candle_core::bail!("unfold supports F32 and F64"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (batch, channels, height, width) = arg.dims4()?;
        let folded = grad_res.contiguous()?.apply_op1_no_bwd(&Fold { batch, channels, height, width })?;
        Ok(Some(folded))
    }
}

impl CustomOp1 for Fold {
    fn name(&self) -> &'static str {
        "fold-3x3"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let shape = Shape::from((self.batch, self.channels, self.height, self.width));
        match storage {
            CpuStorage::F32(d) => Ok((CpuStorage::F32(fold!(d, layout, self, f32)), shape)),
            CpuStorage::F64(d) => Ok((CpuStorage::F64(fold!(d, layout, self, f64)), shape)),
            _ => candle_core::bail!("fold supports F32 and F64"),
        }
    }
}

/// Training-mode batch normalisation of `x [B, C, H, W]` over `(B, H, W)` per channel:
/// `y = (x - mean) / sqrt(var + eps) * weight + bias` with the batch's biased variance.
/// Returns `y` and the batch `[C]` mean and biased variance (detached), for the running
/// statistics.
pub fn batch_norm_train(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<(Tensor, Tensor, Tensor)> {
    let x = x.contiguous()?;
    let moments = x.apply_op1_no_bwd(&ChannelMoments)?; // [2, C]
    let y = x.apply_op3(&weight.contiguous()?, &bias.contiguous()?, BatchNormTrain { eps })?;
    Ok((y, moments.get(0)?, moments.get(1)?))
}

struct ChannelMoments;
struct BatchNormTrain {
    eps: f64,
}
/// `(x, weight, dy)` to `[dx (B*C*H*W) | dweight (C) | dbias (C)]`.
struct BatchNormBackward {
    eps: f64,
}

/// Per-channel mean and biased variance of a contiguous `[B, C, ...]` buffer, in f64.
fn channel_moments<T: Copy + Into<f64>>(data: &[T], batch: usize, channels: usize, inner: usize) -> Vec<(f64, f64)> {
    let n = (batch * inner) as f64;
    (0..channels)
        .map(|c| {
            let mut sum = 0.0;
            let mut sq = 0.0;
            for b in 0..batch {
                for &v in &data[(b * channels + c) * inner..(b * channels + c + 1) * inner] {
                    let v: f64 = v.into();
                    sum += v;
                    sq += v * v;
                }
            }
            let mean = sum / n;
            (mean, (sq / n - mean * mean).max(0.0))
        })
        .collect()
}

fn bn_dims(layout: &Layout) -> Result<(usize, usize, usize, usize)> {
    let dims = layout.shape().dims();
    if dims.len() < 2 {
        candle_core::bail!("batch norm needs [B, C, ...], got {dims:?}");
    }
    let (start, _) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("batch norm: input must be contiguous".into()))?;
    Ok((dims[0], dims[1], dims[2..].iter().product(), start))
}

macro_rules! bn_forward {
    ($x:expr, $lx:expr, $w:expr, $lw:expr, $b:expr, $lb:expr, $eps:expr, $t:ty) => {{
        let (batch, channels, inner, start) = bn_dims($lx)?;
        let x = &$x[start..start + batch * channels * inner];
        let w = &$w[$lw.start_offset()..$lw.start_offset() + channels];
        let bias = &$b[$lb.start_offset()..$lb.start_offset() + channels];
        let moments = channel_moments(x, batch, channels, inner);
        let mut y: Vec<$t> = vec![0 as $t; x.len()];
        for c in 0..channels {
            let (mean, var) = moments[c];
            let scale = (w[c] as f64 / (var + $eps).sqrt()) as $t;
            let shift = (bias[c] as f64 - mean * scale as f64) as $t;
            for b in 0..batch {
                let range = (b * channels + c) * inner..(b * channels + c + 1) * inner;
                for (o, &v) in y[range.clone()].iter_mut().zip(&x[range]) {
                    *o = v * scale + shift;
                }
            }
        }
        y
    }};
}

macro_rules! bn_backward {
    ($x:expr, $lx:expr, $w:expr, $lw:expr, $dy:expr, $ldy:expr, $eps:expr, $t:ty) => {{
        let (batch, channels, inner, start) = bn_dims($lx)?;
        let total = batch * channels * inner;
        let x = &$x[start..start + total];
        let w = &$w[$lw.start_offset()..$lw.start_offset() + channels];
        let dy = &$dy[$ldy.start_offset()..$ldy.start_offset() + total];
        let moments = channel_moments(x, batch, channels, inner);
        let n = (batch * inner) as f64;
        let mut out: Vec<$t> = vec![0 as $t; total + 2 * channels];
        for c in 0..channels {
            let (mean, var) = moments[c];
            let inv_std = 1.0 / (var + $eps).sqrt();
            let (mut dbias, mut dweight) = (0.0f64, 0.0f64);
            for b in 0..batch {
                let range = (b * channels + c) * inner..(b * channels + c + 1) * inner;
                for (&g, &v) in dy[range.clone()].iter().zip(&x[range]) {
                    dbias += g as f64;
                    dweight += g as f64 * (v as f64 - mean) * inv_std;
                }
            }
            let k = w[c] as f64 * inv_std / n;
            for b in 0..batch {
                let range = (b * channels + c) * inner..(b * channels + c + 1) * inner;
                for i in range {
                    let xhat = (x[i] as f64 - mean) * inv_std;
                    out[i] = (k * (n * dy[i] as f64 - dbias - xhat * dweight)) as $t;
                }
            }
            out[total + c] = dweight as $t;
            out[total + channels + c] = dbias as $t;
        }
        out
    }};
}

impl CustomOp1 for ChannelMoments {
    fn name(&self) -> &'static str {
        "channel-moments"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (batch, channels, inner, start) = bn_dims(layout)?;
        let shape = Shape::from((2, channels));
        let flat = |m: Vec<(f64, f64)>| m.iter().map(|p| p.0).chain(m.iter().map(|p| p.1)).collect::<Vec<f64>>();
        let n = batch * channels * inner;
        match storage {
            CpuStorage::F32(d) => {
                let m = flat(channel_moments(&d[start..start + n], batch, channels, inner));
                Ok((CpuStorage::F32(m.into_iter().map(|v| v as f32).collect()), shape))
            }
            CpuStorage::F64(d) => {
                Ok((CpuStorage::F64(flat(channel_moments(&d[start..start + n], batch, channels, inner))), shape))
            }
            _ => candle_core::bail!("batch norm supports F32 and F64"),
        }
    }
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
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
        let shape = l1.shape().clone();
        match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                Ok((CpuStorage::F32(bn_forward!(x, l1, w, l2, b, l3, self.eps, f32)), shape))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                Ok((CpuStorage::F64(bn_forward!(x, l1, w, l2, b, l3, self.eps, f64)), shape))
            }
            _ => candle_core::bail!("batch norm supports F32 and F64, all arguments alike"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let total = x.elem_count();
        let c = weight.elem_count();
        let all = x.apply_op3_no_bwd(weight, &grad.contiguous()?, &BatchNormBackward { eps: self.eps })?;
        let dx = all.narrow(0, 0, total)?.reshape(x.shape())?;
        let dweight = all.narrow(0, total, c)?.reshape(weight.shape())?;
        let dbias = all.narrow(0, total + c, c)?.reshape(weight.shape())?;
        Ok((Some(dx), Some(dweight), Some(dbias)))
    }
}

impl CustomOp3 for BatchNormBackward {
    fn name(&self) -> &'static str {
        "batch-norm-train-backward"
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
        let n = l1.shape().elem_count() + 2 * l2.shape().elem_count();
        match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(g)) => {
                Ok((CpuStorage::F32(bn_backward!(x, l1, w, l2, g, l3, self.eps, f32)), Shape::from(n)))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(g)) => {
                Ok((CpuStorage::F64(bn_backward!(x, l1, w, l2, g, l3, self.eps, f64)), Shape::from(n)))
            }
            _ => candle_core::bail!("batch norm supports F32 and F64, all arguments alike"),
        }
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

    /// The unfold convolution equals candle's convolution, and so do its input, weight and bias
    /// gradients.
    #[test]
    fn conv3x3_matches_candle() {
        let d = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (3, 2, 6, 5), &d).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 2, 3, 3), &d).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f64, 1.0, 4, &d).unwrap()).unwrap();
        let r = Tensor::randn(0f64, 1.0, (3, 4, 6, 5), &d).unwrap();
        let ours = conv3x3(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        let theirs = x
            .as_tensor()
            .conv2d(w.as_tensor(), 1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.as_tensor().reshape((1, 4, 1, 1)).unwrap())
            .unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(diff(&ours, &theirs) < 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &w, &b] {
            assert!(diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-10);
        }
    }

    /// The fused batch norm equals candle-nn's training-mode batch norm, and so do the gradients.
    #[test]
    fn batch_norm_matches_candle_nn() {
        use candle_core::{DType, ModuleT};
        let d = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0.5f64, 2.0, (4, 3, 5, 2), &d).unwrap()).unwrap();
        let varmap = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F64, &d);
        let bn = candle_nn::batch_norm(3, candle_nn::BatchNormConfig::default(), vb).unwrap();
        let (w, b) = bn.weight_and_bias().unwrap();
        let (w, b) = (w.clone(), b.clone());
        let r = Tensor::randn(0f64, 1.0, (4, 3, 5, 2), &d).unwrap();
        let (ours, mean, var) = batch_norm_train(x.as_tensor(), &w, &b, 1e-5).unwrap();
        let theirs = bn.forward_t(x.as_tensor(), true).unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(diff(&ours, &theirs) < 1e-10);
        let flat = x.as_tensor().transpose(0, 1).unwrap().flatten_from(1).unwrap();
        assert!(diff(&mean, &flat.mean(1).unwrap()) < 1e-12);
        assert!(diff(&var, &flat.var(1).unwrap().affine(39.0 / 40.0, 0.0).unwrap()) < 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for t in [x.as_tensor(), &w, &b] {
            assert!(diff(g1.get(t).unwrap(), g2.get(t).unwrap()) < 1e-9);
        }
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
}
