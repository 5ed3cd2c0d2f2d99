//! CPU kernels that candle lacks or gets wrong, as custom ops (F32 and F64).
//!
//! - [`conv3x3`]: a 3x3 convolution with padding 1 as `unfold` (im2col) followed by one
//!   batched matrix product; its backward is two matrix products and a `fold`. candle's own
//!   convolution backward runs a direct transposed convolution that dominated training time.
//! - [`max_pool2x2`]: 2x2 max pooling with a gradient that is right also at ties.
//!
//! Max pooling: candle's `max_pool2d` backward scales the gradient by the fraction of tied maxima (a quarter of
//! the right value for a unique maximum), and `max` over a dimension hands the full gradient to
//! every tied element. Ties are common here: the black background makes whole windows equal. This
//! op splits each window's gradient evenly among its maxima (a proper subgradient that sums to
//! one per window), in one pass forward and one backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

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
/// `bias [O]` to `[B, O, H, W]`.
pub fn conv3x3(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let o = weight.dim(0)?;
    let columns = x.contiguous()?.apply_op1(Unfold)?; // [B, C*9, H*W]
    let out = weight.reshape((o, c * 9))?.broadcast_matmul(&columns)?; // [B, O, H*W]
    let out = match bias {
        Some(bias) => out.broadcast_add(&bias.reshape((o, 1))?)?,
        None => out,
    };
    out.reshape((b, o, h, w))
}

/// `[B, C, H, W]` to `[B, C*9, H*W]`: row `c*9 + 3*ky + kx`, column `y*W + x` holds
/// `x[c, y + ky - 1, x + kx - 1]`, zero outside the image.
struct Unfold;
/// The adjoint of [`Unfold`]: sums each column entry back into the pixel it came from.
struct Fold {
    height: usize,
    width: usize,
}

macro_rules! unfold {
    ($data:expr, $layout:expr, $t:ty) => {{
        let (planes, h, w, start, plane) = dims($layout)?;
        let data = &$data[start..start + planes * plane];
        let mut out: Vec<$t> = vec![0 as $t; planes * 9 * plane];
        for p in 0..planes {
            let src = &data[p * plane..(p + 1) * plane];
            for ky in 0..3 {
                for kx in 0..3 {
                    let row = &mut out[(p * 9 + ky * 3 + kx) * plane..(p * 9 + ky * 3 + kx + 1) * plane];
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
    ($data:expr, $layout:expr, $h:expr, $w:expr, $t:ty) => {{
        let (rows, hw) = $layout.shape().dims3().map(|(b, r, n)| (b * r, n))?;
        let (start, _) = $layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("fold: input must be contiguous".into()))?;
        let data = &$data[start..start + rows * hw];
        let (h, w) = ($h, $w);
        let planes = rows / 9;
        let mut out: Vec<$t> = vec![0 as $t; planes * hw];
        for p in 0..planes {
            let dst = &mut out[p * hw..(p + 1) * hw];
            for ky in 0..3 {
                for kx in 0..3 {
                    let row = &data[(p * 9 + ky * 3 + kx) * hw..(p * 9 + ky * 3 + kx + 1) * hw];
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
        let shape = Shape::from((b, c * 9, h * w));
        match storage {
            CpuStorage::F32(d) => Ok((CpuStorage::F32(unfold!(d, layout, f32)), shape)),
            CpuStorage::F64(d) => Ok((CpuStorage::F64(unfold!(d, layout, f64)), shape)),
            _ => candle_core::bail!("unfold supports F32 and F64"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, height, width) = arg.dims4()?;
        let folded = grad_res.contiguous()?.apply_op1_no_bwd(&Fold { height, width })?;
        Ok(Some(folded.reshape(arg.shape())?))
    }
}

impl CustomOp1 for Fold {
    fn name(&self) -> &'static str {
        "fold-3x3"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, rows, _) = layout.shape().dims3()?;
        let shape = Shape::from((b, rows / 9, self.height * self.width));
        match storage {
            CpuStorage::F32(d) => Ok((CpuStorage::F32(fold!(d, layout, self.height, self.width, f32)), shape)),
            CpuStorage::F64(d) => Ok((CpuStorage::F64(fold!(d, layout, self.height, self.width, f64)), shape)),
            _ => candle_core::bail!("fold supports F32 and F64"),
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
