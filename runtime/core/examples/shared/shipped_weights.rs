//! The shipped model's weights files, compiled in as 4-byte aligned statics so that they can be
//! read as `f32` words in place (on a board, a flash section). Included by the examples
//! (`#[path]`).

/// A file's bytes, 4-byte aligned.
#[repr(C, align(4))]
pub struct Aligned<const N: usize>(pub [u8; N]);

/// `models/default/perception.weights` (f32).
pub static WEIGHTS: Aligned<{ include_bytes!("../../../../models/default/perception.weights").len() }> =
    Aligned(*include_bytes!("../../../../models/default/perception.weights"));
/// `models/default/perception.int8.weights` (element type 1).
pub static INT8_WEIGHTS: Aligned<{ include_bytes!("../../../../models/default/perception.int8.weights").len() }> =
    Aligned(*include_bytes!("../../../../models/default/perception.int8.weights"));
