//! The gallery of enrolled objects and the on-device adaptation step. `no_std`, no heap.
//!
//! Objects are enrolled as support embeddings (the recurrent state after T glimpses) under a
//! label; objects with the same label are that class's K shots. [`Gallery::adapt`] builds the
//! classifier exactly as the trainer's inner loop does (Proto-MAML, `trainer::head::adapt`):
//! row `c` of the weight is `2 * mean_c`, its bias `-|mean_c|^2`, then one gradient step per step
//! size on the mean support cross-entropy, with the closed-form gradient
//! `G = (softmax(E W^T + b) - Y) / n`, `dW = G^T E`, `db = sum_rows(G)`.
//!
//! What the head sees of a state is the model's [`Embedding`] rule: the state itself, or the
//! state scaled to a meta-learned length (a normalised prototype head: its logits are the scaled
//! cosine similarity to each class direction, up to a term common to all classes). A head may
//! also have a *centre* ([`Head::centre`], SimpleShot's centring): the mean state of the
//! meta-training objects, subtracted from every state before the rule, so that a normalised head
//! compares the directions in which objects differ rather than the one they share. Objects are
//! stored as enrolled (the state); the centre and the rule are applied by [`Gallery::adapt`] and
//! [`Gallery::classify`], so a gallery file stays the same whatever the head.
//!
//! Capacities are const generics: `OBJECTS` support objects, embeddings of at most `DIM` values,
//! `CLASSES` labels. Exceeding one is a [`GalleryError`] naming it, never a panic.
//!
//! Numbers stay finite: any finite embeddings (up to `f32::MAX`) with step sizes in range
//! ([`MAX_STEP_SIZE`]) give a finite head and finite probabilities that sum to 1. The softmax
//! subtracts the largest logit (log-sum-exp), and a gallery or state whose values exceed 2^20
//! is computed in a power-of-two scaled form (see [`Gallery::adapt`]) so that no sum of squares
//! or dot product overflows; below 2^20 the arithmetic is the plain formulas', bit for bit. A
//! non-finite result would be an error ([`GalleryError::ResultNotFinite`]), never a NaN score.

use heapless::Vec;

/// Longest label, in bytes.
pub const NAME_CAPACITY: usize = 48;

/// A label.
pub type Name = heapless::String<NAME_CAPACITY>;

/// Why the gallery refused an operation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GalleryError {
    #[error("the gallery's object capacity ({0}) is full")]
    ObjectsFull(usize),
    #[error("the gallery's class capacity ({0}) is full")]
    ClassesFull(usize),
    #[error("embedding size {got} does not match the gallery's {expected}")]
    EmbeddingSize { got: usize, expected: usize },
    #[error("embedding size {0} exceeds the gallery's capacity ({1})")]
    DimensionCapacity(usize, usize),
    #[error("labels are at most {NAME_CAPACITY} bytes (got {0})")]
    NameTooLong(usize),
    #[error("an empty label")]
    EmptyName,
    #[error("labels must be printable: no control characters (such as a newline)")]
    UnprintableName,
    #[error("the embedding has a NaN or infinite value")]
    NotFinite,
    #[error("no object is enrolled")]
    Empty,
    #[error("the gallery changed since the last adaptation")]
    NotAdapted,
    #[error("a score buffer of {got} values for {classes} classes")]
    ScoresBuffer { got: usize, classes: usize },
    /// A step size that is NaN, infinite or outside `[-MAX_STEP_SIZE, MAX_STEP_SIZE]`.
    #[error("step size {index} is not finite or outside [-{MAX_STEP_SIZE}, {MAX_STEP_SIZE}]")]
    StepSize { index: usize },
    /// A normalised embedding's scale that is NaN, infinite, 0 or negative.
    #[error("the normalised embedding's scale is not finite and above 0")]
    EmbeddingScale,
    /// A centre whose length is not the gallery's embedding size.
    #[error("a centre of {got} values for embeddings of {expected}")]
    CentreSize { got: usize, expected: usize },
    /// A centre value that is NaN, infinite or larger in magnitude than [`MAX_CENTRE`].
    #[error("centre value {index} is not finite or exceeds {MAX_CENTRE} in magnitude")]
    CentreValue { index: usize },
    /// A head value or a logit overflowed. Finite embeddings with step sizes in range do not
    /// get here (the scaled form bounds every value); it guards what the bound does not cover.
    #[error("a head value or score is not finite (step sizes too large for these embeddings?)")]
    ResultNotFinite,
}

/// The largest step size magnitude: [`Gallery::adapt`] takes step sizes that are finite and in
/// `[-MAX_STEP_SIZE, MAX_STEP_SIZE]` ([`check_step_sizes`]).
///
/// Why this range: a step moves each weight of a class row by at most `|alpha|` times the
/// largest embedding value (the gradient of the mean cross-entropy sums `|p - y| / n <= 1 / n`
/// over the `n` objects) and its bias by at most `|alpha|`, against a prototype row of
/// `2 * mean`: at 100, one step can outweigh the prototype initialisation fifty times over,
/// which no trained head does. The trainer starts the meta-learned step sizes at
/// `adaptation.initial_step_size` (0.1 in the shipped config) and the shipped model's single
/// step is 0.138, 700 times inside the bound. Negative values are allowed because the trainer
/// does not constrain the sign of a meta-learned step. With at most 64 steps (the runtime's
/// limit) the head stays within `(2 + 6400)` times the embeddings' scale: no overflow.
pub const MAX_STEP_SIZE: f32 = 100.0;

/// Refuses a step size that is NaN, infinite or outside `[-MAX_STEP_SIZE, MAX_STEP_SIZE]`,
/// naming the first ([`GalleryError::StepSize`]).
pub fn check_step_sizes(step_sizes: &[f32]) -> Result<(), GalleryError> {
    match step_sizes.iter().position(|a| !(a.is_finite() && a.abs() <= MAX_STEP_SIZE)) {
        Some(index) => Err(GalleryError::StepSize { index }),
        None => Ok(()),
    }
}

/// Magnitudes up to this are used as they are, so the numbers of every usual state are the
/// plain formulas', bit for bit; a state (or a normalised scale) beyond it is scaled by a power
/// of two first, exactly. With values at most 2^20, `DIM` of them and at most 64 steps of at
/// most [`MAX_STEP_SIZE`], no logit comes near `f32::MAX` (about 2^128).
const UNSCALED: f32 = 1_048_576.0;

/// `v * 2^n`, exact unless it leaves the normal range; `v` itself when `n` is 0.
#[inline]
fn scaled(v: f32, n: i32) -> f32 {
    if n == 0 {
        v
    } else {
        libm::scalbnf(v, n)
    }
}

/// The power of two that brings a magnitude above [`UNSCALED`] into `[1, 2)`; 0 for any other.
fn exponent_of(magnitude: f32) -> i32 {
    if magnitude > UNSCALED {
        libm::ilogbf(magnitude)
    } else {
        0
    }
}

/// A state `x` as an embedding rule sees it, in a scaled form: the embedding is
/// `2^exp * factor * (x * 2^-shift)`, with every `|factor * x_i * 2^-shift|` at most 2^20 (and
/// below 2 once `shift` or `exp` is above 0). `shift` and `exp` are 0 for any state and scale
/// up to 2^20, where the form is the plain `factor * x`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Seen {
    shift: i32,
    factor: f32,
    exp: i32,
}

/// The smallest norm [`Embedding::Normalised`] divides by: a state shorter than this is scaled
/// by `scale / NORM_FLOOR` (the trainer's `HeadInput` uses the same constant).
pub const NORM_FLOOR: f32 = 1e-6;

/// What the head sees of a state `x` (`H` values).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Embedding {
    /// `x` itself (the prototype head on squared Euclidean distances).
    State,
    /// `scale * x / max(|x|, NORM_FLOOR)`: every embedding on the sphere of radius `scale`.
    Normalised { scale: f32 },
}

impl Embedding {
    /// The factor the rule multiplies `x` by. The norm is taken of `x` scaled by a power of two
    /// when its values exceed 2^20, so a long state does not overflow the sum of squares (the
    /// factor of a state longer than `f32::MAX` underflows towards 0, as it should).
    pub fn factor(self, x: &[f32]) -> f32 {
        let seen = self.seen(x);
        scaled(seen.factor, seen.exp - seen.shift)
    }

    /// `x` seen through the rule, in the scaled form [`Seen`].
    fn seen(self, x: &[f32]) -> Seen {
        let largest = x.iter().fold(0f32, |a, v| a.max(v.abs()));
        let shift = exponent_of(largest);
        match self {
            Embedding::State => Seen { shift, factor: 1.0, exp: shift },
            Embedding::Normalised { scale } => {
                // |x| = 2^shift |x 2^-shift|, and scale = 2^exp (scale 2^-exp): the powers of two
                // cancel in `scale / |x|` but for `exp`. A shifted state is longer than 2^20, so
                // the floor only ever applies unshifted.
                let exp = exponent_of(scale.abs());
                let norm = libm::sqrtf(
                    x.iter()
                        .map(|&v| {
                            let v = scaled(v, -shift);
                            v * v
                        })
                        .sum::<f32>(),
                );
                Seen { shift, factor: scaled(scale, -exp) / norm.max(NORM_FLOOR), exp }
            }
        }
    }
}

/// The largest magnitude of a centre value: a centre is a mean state, and the GRU's states lie
/// in `[-1, 1]`; the bound keeps `x - centre` finite for every finite `x` (it rounds to at most
/// `f32::MAX`, whose half ulp is 2^103).
pub const MAX_CENTRE: f32 = 1_048_576.0;

/// The adapted head's recipe: the closed-form step sizes, the centre and the embedding rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Head<'a> {
    pub step_sizes: &'a [f32],
    pub embedding: Embedding,
    /// Subtracted from every state before `embedding` sees it: one value per state value, or
    /// empty for none.
    pub centre: &'a [f32],
}

impl<'a> Head<'a> {
    /// The prototype head on the state itself, with `step_sizes`.
    pub const fn on_states(step_sizes: &'a [f32]) -> Self {
        Head { step_sizes, embedding: Embedding::State, centre: &[] }
    }

    /// The prototype head of `step_sizes` on the states seen through `embedding`, uncentred.
    pub const fn new(step_sizes: &'a [f32], embedding: Embedding) -> Self {
        Head { step_sizes, embedding, centre: &[] }
    }

    /// The same head with `centre` subtracted from every state first.
    pub const fn centred(self, centre: &'a [f32]) -> Self {
        Head { centre, ..self }
    }

    /// Checks the recipe: every step size finite and in `[-MAX_STEP_SIZE, MAX_STEP_SIZE]`
    /// ([`GalleryError::StepSize`]), a normalised scale finite and above 0
    /// ([`GalleryError::EmbeddingScale`]), every centre value finite and at most
    /// [`MAX_CENTRE`] in magnitude ([`GalleryError::CentreValue`]). [`Gallery::adapt`] calls it
    /// first (and checks the centre's length against the gallery's).
    pub fn validate(&self) -> Result<(), GalleryError> {
        check_step_sizes(self.step_sizes)?;
        if let Some(index) = self.centre.iter().position(|c| !(c.is_finite() && c.abs() <= MAX_CENTRE)) {
            return Err(GalleryError::CentreValue { index });
        }
        match self.embedding {
            Embedding::Normalised { scale } if !(scale.is_finite() && scale > 0.0) => Err(GalleryError::EmbeddingScale),
            _ => Ok(()),
        }
    }
}

/// `x - centre` into `buffer`, or `x` itself for an empty centre (`centre`, when not empty, has
/// `x.len()` values).
fn centred<'b>(x: &'b [f32], centre: &[f32], buffer: &'b mut [f32]) -> &'b [f32] {
    if centre.is_empty() {
        return x;
    }
    let out = &mut buffer[..x.len()];
    for ((o, &v), &c) in out.iter_mut().zip(x).zip(centre) {
        *o = v - c;
    }
    out
}

/// One support object: its class (index into the labels) and embedding (first `dim` values).
#[derive(Clone, Debug, PartialEq)]
pub struct Enrolled<const DIM: usize> {
    pub class: usize,
    pub embedding: [f32; DIM],
}

/// The score an open-set decision is judged by: a decision is *known* when its score reaches
/// the threshold ([`UnknownRule`]), otherwise the object is reported as unknown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum OpenSetScore {
    /// The softmax probability of the chosen label: how the labels compare with one another.
    #[default]
    Confidence,
    /// The largest cosine similarity between the embedding and any enrolled object's: how near
    /// the object is to anything enrolled at all.
    SupportCosine,
}

impl OpenSetScore {
    /// Its name in manifests and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            OpenSetScore::Confidence => "confidence",
            OpenSetScore::SupportCosine => "support-cosine",
        }
    }

    /// The score named `name` ([`OpenSetScore::name`]).
    pub fn from_name(name: &str) -> Option<OpenSetScore> {
        [OpenSetScore::Confidence, OpenSetScore::SupportCosine].into_iter().find(|s| s.name() == name)
    }

    /// The closed range its values lie in (a threshold outside it is meaningless).
    pub const fn range(self) -> (f32, f32) {
        match self {
            OpenSetScore::Confidence => (0.0, 1.0),
            OpenSetScore::SupportCosine => (-1.0, 1.0),
        }
    }
}

/// When a decision is known: its [`OpenSetScore`] at least `below`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnknownRule {
    pub score: OpenSetScore,
    pub below: f32,
}

impl UnknownRule {
    /// Every decision known (a confidence is never below 0).
    pub const ACCEPT_ALL: UnknownRule = UnknownRule { score: OpenSetScore::Confidence, below: 0.0 };

    /// Known by confidence at `threshold`.
    pub const fn confidence(threshold: f32) -> UnknownRule {
        UnknownRule { score: OpenSetScore::Confidence, below: threshold }
    }
}

/// The classifier's answer for one embedding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// Index of the most likely label.
    pub class: usize,
    /// Its softmax probability.
    pub confidence: f32,
    /// The largest cosine similarity to an enrolled object's embedding, in `[-1, 1]` (-1 for an
    /// embedding or supports of all zeros).
    pub support_cosine: f32,
    /// The rule's score at least its threshold.
    pub known: bool,
}

impl Decision {
    /// The decision's value of `score`.
    pub const fn score(&self, score: OpenSetScore) -> f32 {
        match score {
            OpenSetScore::Confidence => self.confidence,
            OpenSetScore::SupportCosine => self.support_cosine,
        }
    }
}

/// The largest cosine similarity between `x` and any of `supports` (each its first `x.len()`
/// values), -1 when there is none or either side is all zeros. Every vector is scaled by a power
/// of two first, `x` by `2^-x_shift` (its [`Seen::shift`]), so that no sum of squares overflows;
/// `x`'s norm is taken once.
fn nearest_cosine<'a>(x: &[f32], x_shift: i32, supports: impl Iterator<Item = &'a [f32]>) -> f32 {
    let nx = x.iter().map(|&v| scaled(v, -x_shift)).map(|v| v * v).sum::<f32>();
    if nx == 0.0 {
        return -1.0;
    }
    let nx = libm::sqrtf(nx);
    supports.fold(-1.0, |best, s| {
        let shift = exponent_of(s.iter().fold(0f32, |m, v| m.max(v.abs())));
        let (mut dot, mut ns) = (0f32, 0f32);
        for (&a, &b) in x.iter().zip(s) {
            let (a, b) = (scaled(a, -x_shift), scaled(b, -shift));
            dot += a * b;
            ns += b * b;
        }
        if ns == 0.0 {
            return best;
        }
        best.max((dot / (nx * libm::sqrtf(ns))).clamp(-1.0, 1.0))
    })
}

/// Enrolled objects, their labels and the adapted linear head.
#[derive(Clone, Debug)]
pub struct Gallery<const OBJECTS: usize, const DIM: usize, const CLASSES: usize> {
    dim: usize,
    labels: Vec<Name, CLASSES>,
    objects: Vec<Enrolled<DIM>, OBJECTS>,
    weight: [[f32; DIM]; CLASSES],
    bias: [f32; CLASSES],
    gradient_weight: [[f32; DIM]; CLASSES],
    gradient_bias: [f32; CLASSES],
    /// The rule of the last adaptation (what `classify` applies).
    embedding: Embedding,
    /// The centre of the last adaptation (its first `dim` values), when `centred`.
    centre: [f32; DIM],
    centred: bool,
    /// The head's scale `k`: the true weights are `2^k weight`, the true biases `2^(2k) bias`
    /// (0 unless an embedding exceeds 2^20).
    exponent: i32,
    adapted: bool,
}

impl<const OBJECTS: usize, const DIM: usize, const CLASSES: usize> Gallery<OBJECTS, DIM, CLASSES> {
    /// An empty gallery for embeddings of `dim` values (checked against `DIM` on first use).
    pub const fn new(dim: usize) -> Self {
        Gallery {
            dim,
            labels: Vec::new(),
            objects: Vec::new(),
            weight: [[0.0; DIM]; CLASSES],
            bias: [0.0; CLASSES],
            gradient_weight: [[0.0; DIM]; CLASSES],
            gradient_bias: [0.0; CLASSES],
            embedding: Embedding::State,
            centre: [0.0; DIM],
            centred: false,
            exponent: 0,
            adapted: false,
        }
    }

    /// Forgets every object and label (the capacities stay), for the next episode.
    pub fn clear(&mut self) {
        self.labels.clear();
        self.objects.clear();
        self.adapted = false;
    }

    /// Embedding size.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The labels, in class order.
    pub fn labels(&self) -> &[Name] {
        &self.labels
    }

    /// The enrolled objects, in enrollment order.
    pub fn objects(&self) -> &[Enrolled<DIM>] {
        &self.objects
    }

    /// Number of enrolled objects.
    pub fn len(&self) -> usize {
        self.objects.len()
    }

    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    /// The class index of `label`, if enrolled.
    pub fn class_of(&self, label: &str) -> Option<usize> {
        self.labels.iter().position(|l| l.as_str() == label)
    }

    /// Enrolls a support object under `label` (a new class if the label is new). Invalidates
    /// the adaptation. On error the gallery is unchanged.
    pub fn enroll(&mut self, label: &str, embedding: &[f32]) -> Result<(), GalleryError> {
        if self.dim > DIM {
            return Err(GalleryError::DimensionCapacity(self.dim, DIM));
        }
        if embedding.len() != self.dim {
            return Err(GalleryError::EmbeddingSize { got: embedding.len(), expected: self.dim });
        }
        if label.is_empty() {
            return Err(GalleryError::EmptyName);
        }
        if label.chars().any(char::is_control) {
            return Err(GalleryError::UnprintableName);
        }
        if !embedding.iter().all(|v| v.is_finite()) {
            return Err(GalleryError::NotFinite);
        }
        if self.objects.is_full() {
            return Err(GalleryError::ObjectsFull(OBJECTS));
        }
        let class = match self.class_of(label) {
            Some(c) => c,
            None => {
                let name = Name::try_from(label).map_err(|_| GalleryError::NameTooLong(label.len()))?;
                self.labels.push(name).map_err(|_| GalleryError::ClassesFull(CLASSES))?;
                self.labels.len() - 1
            }
        };
        let mut values = [0.0; DIM];
        values[..self.dim].copy_from_slice(embedding);
        // Capacity was checked above, so the push cannot hand the object back.
        let _ = self.objects.push(Enrolled { class, embedding: values });
        self.adapted = false;
        Ok(())
    }

    /// Removes every object labelled `label` and the label; returns how many objects went.
    pub fn remove(&mut self, label: &str) -> usize {
        let Some(class) = self.class_of(label) else { return 0 };
        let before = self.objects.len();
        self.objects.retain(|o| o.class != class);
        for o in self.objects.iter_mut() {
            if o.class > class {
                o.class -= 1;
            }
        }
        self.labels.remove(class);
        self.adapted = false;
        before - self.objects.len()
    }

    /// Builds the head from the support objects, each seen through `head.embedding`:
    /// prototypes, then one closed-form gradient step per entry of `head.step_sizes`. The head
    /// is checked first ([`Head::validate`]: on error the gallery is unchanged).
    ///
    /// The head is kept in a scaled form so that any finite embeddings give finite numbers:
    /// with `k` the power of two of the largest embedding value (0 up to 2^20), the stored
    /// weights are the true ones times `2^-k` and the biases times `2^-2k`, the logits are
    /// computed in those units and the softmax multiplies their differences back by `2^2k`.
    /// Powers of two scale exactly, so this is the plain computation wherever that one does not
    /// overflow (bar values that would underflow to subnormals), and for `k = 0` it is the plain
    /// computation itself. A non-finite value is [`GalleryError::ResultNotFinite`].
    // Class indices address several parallel arrays at once.
    #[allow(clippy::needless_range_loop)]
    pub fn adapt(&mut self, head: Head<'_>) -> Result<(), GalleryError> {
        if self.objects.is_empty() {
            return Err(GalleryError::Empty);
        }
        head.validate()?;
        let d = self.dim;
        if !head.centre.is_empty() && head.centre.len() != d {
            return Err(GalleryError::CentreSize { got: head.centre.len(), expected: d });
        }
        self.adapted = false;
        let classes = self.labels.len();
        self.embedding = head.embedding;
        self.centred = !head.centre.is_empty();
        self.centre[..d].fill(0.0);
        if self.centred {
            self.centre[..d].copy_from_slice(head.centre);
        }
        let centre = head.centre;
        let mut buffer = [0.0f32; DIM];
        let k = self
            .objects
            .iter()
            .map(|o| head.embedding.seen(centred(&o.embedding[..d], centre, &mut buffer)).exp)
            .max()
            .unwrap_or(0);
        self.exponent = k;
        let mut counts = [0usize; CLASSES];
        for row in self.weight[..classes].iter_mut() {
            row[..d].fill(0.0);
        }
        for o in &self.objects {
            counts[o.class] += 1;
            let e = centred(&o.embedding[..d], centre, &mut buffer);
            let seen = head.embedding.seen(e);
            let (f, to_head) = (seen.factor, seen.exp - k);
            for (w, e) in self.weight[o.class][..d].iter_mut().zip(e) {
                *w += scaled(f * scaled(*e, -seen.shift), to_head);
            }
        }
        for c in 0..classes {
            let inv = 1.0 / counts[c] as f32;
            let mut norm = 0.0;
            for w in self.weight[c][..d].iter_mut() {
                let mean = *w * inv;
                norm += mean * mean;
                *w = 2.0 * mean;
            }
            self.bias[c] = -norm;
        }
        let n = self.objects.len() as f32;
        let mut probabilities = [0.0f32; CLASSES];
        for &alpha in head.step_sizes {
            for row in self.gradient_weight[..classes].iter_mut() {
                row[..d].fill(0.0);
            }
            self.gradient_bias[..classes].fill(0.0);
            for o in &self.objects {
                let e = centred(&o.embedding[..d], centre, &mut buffer);
                let seen = head.embedding.seen(e);
                let to_head = seen.exp - k;
                self.softmax_into(e, seen, to_head, 0, 2 * k, &mut probabilities[..classes])?;
                for c in 0..classes {
                    let g = (probabilities[c] - f32::from(u8::from(c == o.class))) / n;
                    self.gradient_bias[c] += g;
                    let gf = g * seen.factor;
                    for (gw, x) in self.gradient_weight[c][..d].iter_mut().zip(e) {
                        *gw += scaled(gf * scaled(*x, -seen.shift), to_head);
                    }
                }
            }
            for c in 0..classes {
                for (w, gw) in self.weight[c][..d].iter_mut().zip(&self.gradient_weight[c][..d]) {
                    *w -= alpha * gw;
                }
                // The bias is in units of 2^2k.
                self.bias[c] -= scaled(alpha * self.gradient_bias[c], -2 * k);
            }
        }
        let finite =
            (0..classes).all(|c| self.bias[c].is_finite() && self.weight[c][..d].iter().all(|w| w.is_finite()));
        if !finite {
            return Err(GalleryError::ResultNotFinite);
        }
        self.adapted = true;
        Ok(())
    }

    /// Whether the head reflects the current objects.
    pub fn is_adapted(&self) -> bool {
        self.adapted
    }

    /// The adapted head's weight row and bias of class `c` (first `dim` values), in the head's
    /// units: the true row is `2^k` times it and the true bias `2^(2k)` times it, with `k`
    /// [`Gallery::head_exponent`] (0, and so the true values, unless an embedding exceeds 2^20).
    pub fn head_row(&self, c: usize) -> (&[f32], f32) {
        (&self.weight[c][..self.dim], self.bias[c])
    }

    /// The power of two `k` of the head's units ([`Gallery::head_row`], [`Gallery::adapt`]).
    pub fn head_exponent(&self) -> i32 {
        self.exponent
    }

    /// The rule of the last adaptation.
    pub fn embedding(&self) -> Embedding {
        self.embedding
    }

    /// Softmax of the head's logits for the state `x` seen as `seen`, into `out` (one value
    /// per label), in the scaled form: the logits are
    /// `2^temperature (bias 2^bias_exp + (factor w . x 2^-shift) 2^dot_exp)`, and the softmax
    /// subtracts the largest before scaling the differences (each at most 0) by `2^temperature`
    /// and exponentiating, so every probability is finite and their sum is at least 1. With
    /// every exponent 0 this is the plain `softmax(bias + factor w . x)`.
    #[allow(clippy::too_many_arguments)]
    fn softmax_into(
        &self,
        x: &[f32],
        seen: Seen,
        dot_exp: i32,
        bias_exp: i32,
        temperature: i32,
        out: &mut [f32],
    ) -> Result<(), GalleryError> {
        let mut max = f32::NEG_INFINITY;
        for (c, p) in out.iter_mut().enumerate() {
            let dot = self.weight[c][..self.dim].iter().zip(x).map(|(w, &v)| w * scaled(v, -seen.shift)).sum::<f32>();
            let logit: f32 = scaled(self.bias[c], bias_exp) + scaled(seen.factor * dot, dot_exp);
            if !logit.is_finite() {
                return Err(GalleryError::ResultNotFinite);
            }
            *p = logit;
            max = max.max(logit);
        }
        let mut total = 0.0;
        for p in out.iter_mut() {
            *p = libm::expf(scaled(*p - max, temperature));
            total += *p;
        }
        for p in out.iter_mut() {
            *p /= total;
        }
        Ok(())
    }

    /// Classifies `embedding`: softmax probabilities into `scores` (one per label) and the
    /// decision, "known" when `rule`'s score reaches its threshold. Any finite embedding gives
    /// finite scores that sum to 1 (a NaN or infinite one is [`GalleryError::NotFinite`]).
    pub fn classify(&self, embedding: &[f32], rule: UnknownRule, scores: &mut [f32]) -> Result<Decision, GalleryError> {
        if !self.adapted {
            return Err(GalleryError::NotAdapted);
        }
        if embedding.len() != self.dim {
            return Err(GalleryError::EmbeddingSize { got: embedding.len(), expected: self.dim });
        }
        let classes = self.labels.len();
        if scores.len() != classes {
            return Err(GalleryError::ScoresBuffer { got: scores.len(), classes });
        }
        if !embedding.iter().all(|v| v.is_finite()) {
            return Err(GalleryError::NotFinite);
        }
        // True logits: 2^(exp + k) factor (w . x 2^-shift) + 2^2k bias; factor out the larger
        // power of two, so that neither term overflows.
        if self.centred {
            let mut buffer = [0.0f32; DIM];
            let x = centred(embedding, &self.centre[..self.dim], &mut buffer);
            self.decide(x, embedding, rule, scores)
        } else {
            self.decide(embedding, embedding, rule, scores)
        }
    }

    /// [`Gallery::classify`] of the state `embedding`, seen by the head as `x` (the state less
    /// the centre, or the state itself).
    fn decide(
        &self,
        x: &[f32],
        embedding: &[f32],
        rule: UnknownRule,
        scores: &mut [f32],
    ) -> Result<Decision, GalleryError> {
        let (seen, k) = (self.embedding.seen(x), self.exponent);
        let t = (seen.exp + k).max(2 * k);
        self.softmax_into(x, seen, seen.exp + k - t, 2 * k - t, t, scores)?;
        let class = scores.iter().enumerate().fold(0, |best, (i, &p)| if p > scores[best] { i } else { best });
        let confidence = scores[class];
        // The open-set score is of the states as enrolled, centre or none (its threshold is
        // calibrated on them); uncentred, `x` is the state itself and its shift holds.
        let shift =
            if self.centred { exponent_of(embedding.iter().fold(0f32, |m, v| m.max(v.abs()))) } else { seen.shift };
        let support_cosine = nearest_cosine(embedding, shift, self.objects.iter().map(|o| &o.embedding[..self.dim]));
        let mut decision = Decision { class, confidence, support_cosine, known: false };
        decision.known = decision.score(rule.score) >= rule.below;
        Ok(decision)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gallery() -> Gallery<6, 4, 3> {
        let mut g = Gallery::new(3);
        g.enroll("mug", &[1.0, 0.0, 0.0]).unwrap();
        g.enroll("chair", &[0.0, 1.0, 0.0]).unwrap();
        g.enroll("mug", &[0.8, 0.2, 0.0]).unwrap();
        g
    }

    #[test]
    fn prototypes_classify_by_nearest_mean() {
        let mut g = gallery();
        assert_eq!(g.classify(&[1.0, 0.0, 0.0], UnknownRule::ACCEPT_ALL, &mut [0.0; 2]), Err(GalleryError::NotAdapted));
        g.adapt(Head::on_states(&[])).unwrap();
        let (w, b) = g.head_row(0);
        assert!((w[0] - 1.8).abs() < 1e-6 && (w[1] - 0.2).abs() < 1e-6, "2 * mean of the mugs");
        assert!((b + 0.82).abs() < 1e-6, "-|mean|^2 = -(0.81 + 0.01)");
        let mut scores = [0.0; 2];
        let d = g.classify(&[0.1, 0.9, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
        assert_eq!(d.class, 1);
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(!g.classify(&[0.1, 0.9, 0.0], UnknownRule::confidence(0.999), &mut scores).unwrap().known);
        // The chair's own direction, scaled: cosine 1 to the chair, whatever its confidence.
        let near = g.classify(&[0.0, 3.0, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
        assert!((near.support_cosine - 1.0).abs() < 1e-6, "{near:?}");
        let rule = UnknownRule { score: OpenSetScore::SupportCosine, below: 0.5 };
        assert!(g.classify(&[0.0, 3.0, 0.0], rule, &mut scores).unwrap().known);
        // Orthogonal to every enrolled object: cosine 0, unknown at 0.5.
        let far = g.classify(&[0.0, 0.0, 1.0], rule, &mut scores).unwrap();
        assert!(far.support_cosine.abs() < 1e-6 && !far.known, "{far:?}");
        // Huge values neither overflow nor change the cosine.
        let huge = g.classify(&[0.0, 3e38, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
        assert!((huge.support_cosine - 1.0).abs() < 1e-6, "{huge:?}");
        assert_eq!(OpenSetScore::from_name("support-cosine"), Some(OpenSetScore::SupportCosine));
        assert_eq!(OpenSetScore::from_name(OpenSetScore::Confidence.name()), Some(OpenSetScore::Confidence));
        assert_eq!(OpenSetScore::from_name("energy"), None);
    }

    #[test]
    fn steps_raise_the_support_likelihood() {
        let support_loss = |steps: &[f32]| {
            let mut g = gallery();
            g.adapt(Head::on_states(steps)).unwrap();
            let mut scores = [0.0; 2];
            g.objects()
                .to_vec()
                .iter()
                .map(|o| {
                    g.classify(&o.embedding[..3], UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
                    -libm::logf(scores[o.class])
                })
                .sum::<f32>()
        };
        let (l0, l1, l2) = (support_loss(&[]), support_loss(&[0.5]), support_loss(&[0.5, 0.5]));
        assert!(l1 < l0 && l2 < l1, "{l0} {l1} {l2}");
    }

    #[test]
    fn a_normalised_head_sees_only_directions() {
        let rule = Embedding::Normalised { scale: 2.0 };
        assert!((rule.factor(&[3.0, 4.0]) - 0.4).abs() < 1e-7, "2 / |(3, 4)|");
        assert_eq!(rule.factor(&[0.0, 0.0]), 2.0 / NORM_FLOOR, "a zero state divides by the floor");
        assert_eq!(Embedding::State.factor(&[3.0, 4.0]), 1.0);
        let mut g = gallery();
        g.adapt(Head::new(&[], rule)).unwrap();
        assert_eq!(g.embedding(), rule);
        let (w, b) = g.head_row(1);
        assert!((w[1] - 4.0).abs() < 1e-6 && (b + 4.0).abs() < 1e-6, "2 * the chair of length 2, -|2|^2");
        g.adapt(Head::new(&[0.3], rule)).unwrap();
        // Lengths do not matter, directions do: a long and a short state decide alike.
        let (mut short, mut long) = ([0.0; 2], [0.0; 2]);
        let a = g.classify(&[0.1, 0.3, 0.05], UnknownRule::ACCEPT_ALL, &mut short).unwrap();
        let b = g.classify(&[10.0, 30.0, 5.0], UnknownRule::ACCEPT_ALL, &mut long).unwrap();
        assert_eq!(a.class, b.class);
        assert!(
            (a.confidence - b.confidence).abs() < 1e-6 && short.iter().zip(&long).all(|(x, y)| (x - y).abs() < 1e-6)
        );
        // On the state itself the long one is far from both prototypes and decides otherwise.
        g.adapt(Head::on_states(&[0.3])).unwrap();
        let c = g.classify(&[10.0, 30.0, 5.0], UnknownRule::ACCEPT_ALL, &mut long).unwrap();
        assert!((c.confidence - a.confidence).abs() > 0.01);
    }

    /// A centred head is the uncentred head of the centred states, bit for bit, while the
    /// open-set score stays of the states as enrolled; a centre of the wrong length or out of
    /// range is refused and changes nothing.
    #[test]
    fn a_centred_head_is_the_head_of_the_centred_states() {
        let centre = [0.6, 0.3, -0.2];
        let rule = Embedding::Normalised { scale: 2.0 };
        let objects: [(&str, [f32; 3]); 4] = [
            ("mug", [1.0, 0.1, 0.0]),
            ("chair", [0.2, 1.0, 0.1]),
            ("mug", [0.9, 0.3, -0.1]),
            ("lamp", [0.5, 0.4, 0.9]),
        ];
        let (mut centred, mut plain) = (Gallery::<6, 4, 3>::new(3), Gallery::<6, 4, 3>::new(3));
        for (label, x) in &objects {
            centred.enroll(label, x).unwrap();
            let shifted: std::vec::Vec<f32> = x.iter().zip(&centre).map(|(v, c)| v - c).collect();
            plain.enroll(label, &shifted).unwrap();
        }
        centred.adapt(Head::new(&[0.3, 0.2], rule).centred(&centre)).unwrap();
        plain.adapt(Head::new(&[0.3, 0.2], rule)).unwrap();
        for c in 0..3 {
            assert_eq!(centred.head_row(c), plain.head_row(c), "class {c}");
        }
        let query = [0.7, 0.2, 0.05];
        let shifted: std::vec::Vec<f32> = query.iter().zip(&centre).map(|(v, c)| v - c).collect();
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        let da = centred.classify(&query, UnknownRule::ACCEPT_ALL, &mut a).unwrap();
        let db = plain.classify(&shifted, UnknownRule::ACCEPT_ALL, &mut b).unwrap();
        assert_eq!((a, da.class, da.confidence), (b, db.class, db.confidence));
        // The nearest support's cosine is of the states as enrolled, centre or none.
        let mut raw = Gallery::<6, 4, 3>::new(3);
        for (label, x) in &objects {
            raw.enroll(label, x).unwrap();
        }
        raw.adapt(Head::new(&[0.3, 0.2], rule)).unwrap();
        let dr = raw.classify(&query, UnknownRule::ACCEPT_ALL, &mut b).unwrap();
        assert_eq!(da.support_cosine, dr.support_cosine);
        assert_ne!(da.support_cosine, db.support_cosine, "the centred states' cosine differs");
        // Refusals: the centre's length, a non-finite or too large value; the head stays.
        let before = centred.head_row(0).0.to_vec();
        for (bad, error) in [
            (&[0.1, 0.2][..], GalleryError::CentreSize { got: 2, expected: 3 }),
            (&[0.1, f32::NAN, 0.0][..], GalleryError::CentreValue { index: 1 }),
            (&[0.1, 0.0, -2e6][..], GalleryError::CentreValue { index: 2 }),
            (&[f32::INFINITY, 0.0, 0.0][..], GalleryError::CentreValue { index: 0 }),
        ] {
            assert_eq!(centred.adapt(Head::new(&[0.3], rule).centred(bad)), Err(error));
            assert!(centred.is_adapted() && centred.head_row(0).0 == &before[..], "{error:?} changed the head");
        }
        // The largest states less the largest centre stay finite, and so does everything after.
        let mut huge = Gallery::<6, 4, 3>::new(3);
        huge.enroll("a", &[f32::MAX, 0.0, -f32::MAX]).unwrap();
        huge.enroll("b", &[-f32::MAX, f32::MAX, 1.0]).unwrap();
        let edge = [MAX_CENTRE, -MAX_CENTRE, MAX_CENTRE];
        for rule in [Embedding::State, rule] {
            huge.adapt(Head::new(&[0.5], rule).centred(&edge)).unwrap();
            let mut p = [0.0; 2];
            let d = huge.classify(&[f32::MAX, -f32::MAX, 0.0], UnknownRule::ACCEPT_ALL, &mut p).unwrap();
            assert!(
                p.iter().all(|v| v.is_finite()) && (p[0] + p[1] - 1.0).abs() < 1e-5 && d.support_cosine.is_finite()
            );
        }
    }

    #[test]
    fn capacities_are_errors_not_panics() {
        let mut g = gallery();
        g.enroll("lamp", &[0.0, 0.0, 1.0]).unwrap();
        assert_eq!(g.enroll("table", &[0.0; 3]), Err(GalleryError::ClassesFull(3)));
        assert_eq!(g.len(), 4, "a refused enrollment changes nothing");
        g.enroll("lamp", &[0.0; 3]).unwrap();
        g.enroll("lamp", &[0.0; 3]).unwrap();
        assert_eq!(g.enroll("lamp", &[0.0; 3]), Err(GalleryError::ObjectsFull(6)));
        assert_eq!(g.enroll("lamp", &[0.0; 2]), Err(GalleryError::EmbeddingSize { got: 2, expected: 3 }));
        assert_eq!(g.enroll(&"x".repeat(49), &[0.0; 3]), Err(GalleryError::ObjectsFull(6)));
        let mut big: Gallery<2, 2, 2> = Gallery::new(3);
        assert_eq!(big.enroll("a", &[0.0; 3]), Err(GalleryError::DimensionCapacity(3, 2)));
        let mut empty: Gallery<2, 3, 2> = Gallery::new(3);
        assert_eq!(empty.adapt(Head::on_states(&[0.1])), Err(GalleryError::Empty));
        assert_eq!(empty.enroll(&"x".repeat(49), &[0.0; 3]), Err(GalleryError::NameTooLong(49)));
        assert_eq!(empty.enroll("mug\nchair\t1", &[0.0; 3]), Err(GalleryError::UnprintableName));
        assert_eq!(empty.enroll("mug", &[0.0, f32::NAN, 0.0]), Err(GalleryError::NotFinite));
        assert_eq!(empty.enroll("mug", &[f32::INFINITY, 0.0, 0.0]), Err(GalleryError::NotFinite));
        assert!(empty.is_empty(), "refused enrollments change nothing");
        empty.enroll("mug 2 (blue)", &[0.0; 3]).unwrap();
    }

    /// Every score finite, in [0, 1], summing to 1; the decision the largest.
    fn assert_probabilities(scores: &[f32], d: &Decision) {
        assert!(scores.iter().all(|p| p.is_finite() && (0.0..=1.0).contains(p)), "{scores:?}");
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{scores:?}");
        assert!(d.confidence.is_finite() && d.confidence == scores[d.class], "{d:?} {scores:?}");
    }

    #[test]
    fn huge_finite_galleries_and_states_give_finite_probabilities() {
        let rules = [Embedding::State, Embedding::Normalised { scale: 2.0 }, Embedding::Normalised { scale: 3e38 }];
        for amp in [1e30f32, 3e38, f32::MAX] {
            for rule in rules {
                for steps in [&[][..], &[0.5, 0.5], &[MAX_STEP_SIZE, -MAX_STEP_SIZE]] {
                    let mut g: Gallery<6, 4, 3> = Gallery::new(3);
                    g.enroll("mug", &[amp, 0.0, 0.0]).unwrap();
                    g.enroll("chair", &[0.0, amp, -amp]).unwrap();
                    g.enroll("mug", &[amp, amp * 0.25, 0.0]).unwrap();
                    g.enroll("lamp", &[-amp, -amp, amp]).unwrap();
                    g.adapt(Head::new(steps, rule)).unwrap();
                    let mut scores = [0.0; 3];
                    for query in [[amp, 0.0, 0.0], [-amp, amp, amp], [1.0, 0.0, 0.0], [0.0; 3], [1e-30, -1e-30, 0.0]] {
                        let d = g.classify(&query, UnknownRule::confidence(0.5), &mut scores).unwrap();
                        assert_probabilities(&scores, &d);
                    }
                    if steps.is_empty() {
                        // The prototypes still decide by direction and distance.
                        assert_eq!(
                            g.classify(&[amp, amp * 0.1, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap().class,
                            0,
                            "{rule:?}"
                        );
                        assert_eq!(
                            g.classify(&[-amp, -amp, amp], UnknownRule::ACCEPT_ALL, &mut scores).unwrap().class,
                            2,
                            "{rule:?}"
                        );
                    }
                }
            }
        }
        // Huge queries on a gallery of usual states, and the other way round, and both mixed.
        let mut g = gallery();
        g.adapt(Head::on_states(&[0.5])).unwrap();
        let mut scores = [0.0; 2];
        for query in [[3e38, 0.0, 0.0], [1e30, -3e38, 1.0], [f32::MAX, f32::MAX, f32::MAX]] {
            let d = g.classify(&query, UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
            assert_probabilities(&scores, &d);
        }
        assert_eq!(
            g.classify(&[3e38, 0.0, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap().class,
            0,
            "far along the mugs"
        );
        assert_eq!(
            g.classify(&[0.0, 3e38, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap().class,
            1,
            "far along the chair"
        );
        g.enroll("lamp", &[0.0, 0.0, 3e38]).unwrap();
        g.adapt(Head::on_states(&[0.5])).unwrap();
        assert!(g.head_exponent() > 0);
        let mut scores = [0.0; 3];
        for query in [[1.0, 0.0, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 1e30], [-3e38, 3e38, -3e38]] {
            let d = g.classify(&query, UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
            assert_probabilities(&scores, &d);
        }
        assert_eq!(g.classify(&[0.0, 0.0, 3e38], UnknownRule::ACCEPT_ALL, &mut scores).unwrap().class, 2);
        // Tiny states underflow to a uniform decision, never to NaN.
        let mut tiny: Gallery<4, 3, 2> = Gallery::new(3);
        tiny.enroll("a", &[1e-30, 0.0, 0.0]).unwrap();
        tiny.enroll("b", &[0.0, 1e-38, 0.0]).unwrap();
        tiny.adapt(Head::on_states(&[0.3])).unwrap();
        let mut scores = [0.0; 2];
        let d = tiny.classify(&[1e-30, 0.0, 0.0], UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
        assert_probabilities(&scores, &d);
    }

    #[test]
    fn scaling_by_a_power_of_two_changes_no_bit_of_a_normalised_decision() {
        // A normalised head sees only directions, and the scaled form is exact: states 2^40
        // times longer (past the 2^20 where scaling starts) decide bit for bit alike.
        let rule = Embedding::Normalised { scale: 2.5 };
        let (mut short, mut long): (Gallery<6, 4, 3>, Gallery<6, 4, 3>) = (Gallery::new(3), Gallery::new(3));
        let states = [
            ("mug", [0.9, 0.1, -0.2]),
            ("chair", [0.1, 0.8, 0.3]),
            ("mug", [0.7, 0.3, 0.0]),
            ("lamp", [0.0, -0.2, 0.9]),
        ];
        let big = libm::scalbnf(1.0, 40);
        for (label, x) in states {
            short.enroll(label, &x).unwrap();
            long.enroll(label, &x.map(|v| v * big)).unwrap();
        }
        for g in [&mut short, &mut long] {
            g.adapt(Head::new(&[0.4, 0.2], rule)).unwrap();
        }
        assert_eq!(long.head_exponent(), 0, "the scale, not the states, sets the head's units");
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        for q in [[0.5, 0.5, 0.1], [0.0, 0.1, 1.0], [-0.3, 0.2, 0.2]] {
            let da = short.classify(&q, UnknownRule::ACCEPT_ALL, &mut a).unwrap();
            let db = long.classify(&q.map(|v| v * big), UnknownRule::ACCEPT_ALL, &mut b).unwrap();
            assert_eq!((da, a.map(f32::to_bits)), (db, b.map(f32::to_bits)));
            // And the short gallery on the long query, and the other way round.
            assert_eq!(short.classify(&q.map(|v| v * big), UnknownRule::ACCEPT_ALL, &mut b).unwrap(), da);
            assert_eq!(long.classify(&q, UnknownRule::ACCEPT_ALL, &mut b).unwrap(), da);
        }
        // |x| itself is past f32::MAX here: the factor is the tiny 2.5 / |x|, not 2.5 / inf = 0.
        let expected = 2.5 / (3e38f64 * core::f64::consts::SQRT_2);
        assert!((rule.factor(&[3e38, 3e38]) as f64 - expected).abs() < 1e-5 * expected, "no overflow in |x|");
        assert_eq!(rule.factor(&[3.0, 4.0]), 0.5);
    }

    #[test]
    fn step_sizes_and_scales_out_of_range_are_refused() {
        let mut g = gallery();
        g.adapt(Head::on_states(&[0.5])).unwrap();
        let before = g.head_row(0).1;
        for (steps, index) in [(&[1e38][..], 0), (&[0.1, -1e6], 1), (&[f32::NAN], 0), (&[0.1, 0.1, f32::INFINITY], 2)] {
            let e = g.adapt(Head::on_states(steps)).unwrap_err();
            assert_eq!(e, GalleryError::StepSize { index });
            assert!(std::format!("{e}").contains(&std::format!("step size {index}")), "{e}");
            assert!(std::format!("{e}").contains("[-100, 100]"), "{e}");
            assert!(g.is_adapted() && g.head_row(0).1 == before, "a refused head changes nothing");
        }
        assert_eq!(check_step_sizes(&[MAX_STEP_SIZE, -MAX_STEP_SIZE, 0.0]), Ok(()));
        assert_eq!(check_step_sizes(&[100.001]), Err(GalleryError::StepSize { index: 0 }));
        for scale in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let head = Head::new(&[], Embedding::Normalised { scale });
            assert_eq!(g.adapt(head), Err(GalleryError::EmbeddingScale));
        }
        // A NaN or infinite query is refused, not scored.
        let mut scores = [0.0; 2];
        assert_eq!(
            g.classify(&[f32::NAN, 0.0, 0.0], UnknownRule::ACCEPT_ALL, &mut scores),
            Err(GalleryError::NotFinite)
        );
        assert_eq!(
            g.classify(&[0.0, f32::NEG_INFINITY, 0.0], UnknownRule::ACCEPT_ALL, &mut scores),
            Err(GalleryError::NotFinite)
        );
    }

    proptest::proptest! {
        #[test]
        fn any_finite_gallery_and_query_give_probabilities(
            values in proptest::collection::vec(proptest::num::f32::NORMAL | proptest::num::f32::SUBNORMAL | proptest::num::f32::ZERO, 12),
            normalised in proptest::bool::ANY,
            steps in proptest::collection::vec(-MAX_STEP_SIZE..=MAX_STEP_SIZE, 0..4),
        ) {
            let rule = if normalised { Embedding::Normalised { scale: 7.0 } } else { Embedding::State };
            let mut g: Gallery<3, 3, 3> = Gallery::new(3);
            for (i, label) in ["a", "b", "a"].iter().enumerate() {
                g.enroll(label, &values[3 * i..3 * i + 3]).unwrap();
            }
            g.adapt(Head::new(&steps, rule)).unwrap();
            let mut scores = [0.0; 2];
            let d = g.classify(&values[9..], UnknownRule::confidence(0.5), &mut scores).unwrap();
            assert_probabilities(&scores, &d);
        }
    }

    #[test]
    fn removing_a_label_reindexes_the_rest() {
        let mut g = gallery();
        g.enroll("lamp", &[0.0, 0.0, 1.0]).unwrap();
        assert_eq!(g.remove("mug"), 2);
        assert_eq!(g.remove("mug"), 0);
        assert_eq!(g.labels().iter().map(|l| l.as_str()).collect::<std::vec::Vec<_>>(), ["chair", "lamp"]);
        g.adapt(Head::on_states(&[0.1])).unwrap();
        assert_eq!(g.classify(&[0.0, 0.0, 1.0], UnknownRule::ACCEPT_ALL, &mut [0.0; 2]).unwrap().class, 1);
    }
}
