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
//! cosine similarity to each class direction, up to a term common to all classes). Objects are
//! stored as enrolled (the state); the rule is applied by [`Gallery::adapt`] and
//! [`Gallery::classify`], so a gallery file stays the same whatever the rule.
//!
//! Capacities are const generics: `OBJECTS` support objects, embeddings of at most `DIM` values,
//! `CLASSES` labels. Exceeding one is a [`GalleryError`] naming it, never a panic.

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
    /// The factor the rule multiplies `x` by.
    pub fn factor(self, x: &[f32]) -> f32 {
        match self {
            Embedding::State => 1.0,
            Embedding::Normalised { scale } => {
                let norm = libm::sqrtf(x.iter().map(|v| v * v).sum::<f32>());
                scale / norm.max(NORM_FLOOR)
            }
        }
    }
}

/// The adapted head's recipe: the closed-form step sizes and the embedding rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Head<'a> {
    pub step_sizes: &'a [f32],
    pub embedding: Embedding,
}

impl<'a> Head<'a> {
    /// The prototype head on the state itself, with `step_sizes`.
    pub const fn on_states(step_sizes: &'a [f32]) -> Self {
        Head { step_sizes, embedding: Embedding::State }
    }
}

/// One support object: its class (index into the labels) and embedding (first `dim` values).
#[derive(Clone, Debug, PartialEq)]
pub struct Enrolled<const DIM: usize> {
    pub class: usize,
    pub embedding: [f32; DIM],
}

/// The classifier's answer for one embedding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// Index of the most likely label.
    pub class: usize,
    /// Its softmax probability.
    pub confidence: f32,
    /// `confidence >= threshold`.
    pub known: bool,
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
    /// prototypes, then one closed-form gradient step per entry of `head.step_sizes`.
    // Class indices address several parallel arrays at once.
    #[allow(clippy::needless_range_loop)]
    pub fn adapt(&mut self, head: Head<'_>) -> Result<(), GalleryError> {
        if self.objects.is_empty() {
            return Err(GalleryError::Empty);
        }
        let (d, classes) = (self.dim, self.labels.len());
        self.embedding = head.embedding;
        let mut counts = [0usize; CLASSES];
        for row in self.weight[..classes].iter_mut() {
            row[..d].fill(0.0);
        }
        for o in &self.objects {
            counts[o.class] += 1;
            let f = head.embedding.factor(&o.embedding[..d]);
            for (w, e) in self.weight[o.class][..d].iter_mut().zip(&o.embedding[..d]) {
                *w += f * e;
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
                let e = &o.embedding[..d];
                let f = head.embedding.factor(e);
                self.softmax_into(e, f, &mut probabilities[..classes]);
                for c in 0..classes {
                    let g = (probabilities[c] - f32::from(u8::from(c == o.class))) / n;
                    self.gradient_bias[c] += g;
                    let gf = g * f;
                    for (gw, x) in self.gradient_weight[c][..d].iter_mut().zip(e) {
                        *gw += gf * x;
                    }
                }
            }
            for c in 0..classes {
                for (w, gw) in self.weight[c][..d].iter_mut().zip(&self.gradient_weight[c][..d]) {
                    *w -= alpha * gw;
                }
                self.bias[c] -= alpha * self.gradient_bias[c];
            }
        }
        self.adapted = true;
        Ok(())
    }

    /// Whether the head reflects the current objects.
    pub fn is_adapted(&self) -> bool {
        self.adapted
    }

    /// The adapted head's weight row and bias of class `c` (first `dim` values).
    pub fn head_row(&self, c: usize) -> (&[f32], f32) {
        (&self.weight[c][..self.dim], self.bias[c])
    }

    /// The rule of the last adaptation.
    pub fn embedding(&self) -> Embedding {
        self.embedding
    }

    /// Softmax of the head's logits for the state `x` scaled by `factor` (the embedding rule's),
    /// into `out` (one value per label).
    fn softmax_into(&self, x: &[f32], factor: f32, out: &mut [f32]) {
        let mut max = f32::NEG_INFINITY;
        for (c, p) in out.iter_mut().enumerate() {
            let logit: f32 =
                self.bias[c] + factor * self.weight[c][..self.dim].iter().zip(x).map(|(w, x)| w * x).sum::<f32>();
            *p = logit;
            max = max.max(logit);
        }
        let mut total = 0.0;
        for p in out.iter_mut() {
            *p = libm::expf(*p - max);
            total += *p;
        }
        for p in out.iter_mut() {
            *p /= total;
        }
    }

    /// Classifies `embedding`: softmax probabilities into `scores` (one per label) and the
    /// decision, "known" when the confidence reaches `threshold`.
    pub fn classify(&self, embedding: &[f32], threshold: f32, scores: &mut [f32]) -> Result<Decision, GalleryError> {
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
        self.softmax_into(embedding, self.embedding.factor(embedding), scores);
        let class = scores.iter().enumerate().fold(0, |best, (i, &p)| if p > scores[best] { i } else { best });
        let confidence = scores[class];
        Ok(Decision { class, confidence, known: confidence >= threshold })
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
        assert_eq!(g.classify(&[1.0, 0.0, 0.0], 0.0, &mut [0.0; 2]), Err(GalleryError::NotAdapted));
        g.adapt(Head::on_states(&[])).unwrap();
        let (w, b) = g.head_row(0);
        assert!((w[0] - 1.8).abs() < 1e-6 && (w[1] - 0.2).abs() < 1e-6, "2 * mean of the mugs");
        assert!((b + 0.82).abs() < 1e-6, "-|mean|^2 = -(0.81 + 0.01)");
        let mut scores = [0.0; 2];
        let d = g.classify(&[0.1, 0.9, 0.0], 0.0, &mut scores).unwrap();
        assert_eq!(d.class, 1);
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(!g.classify(&[0.1, 0.9, 0.0], 0.999, &mut scores).unwrap().known);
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
                    g.classify(&o.embedding[..3], 0.0, &mut scores).unwrap();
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
        g.adapt(Head { step_sizes: &[], embedding: rule }).unwrap();
        assert_eq!(g.embedding(), rule);
        let (w, b) = g.head_row(1);
        assert!((w[1] - 4.0).abs() < 1e-6 && (b + 4.0).abs() < 1e-6, "2 * the chair of length 2, -|2|^2");
        g.adapt(Head { step_sizes: &[0.3], embedding: rule }).unwrap();
        // Lengths do not matter, directions do: a long and a short state decide alike.
        let (mut short, mut long) = ([0.0; 2], [0.0; 2]);
        let a = g.classify(&[0.1, 0.3, 0.05], 0.0, &mut short).unwrap();
        let b = g.classify(&[10.0, 30.0, 5.0], 0.0, &mut long).unwrap();
        assert_eq!(a.class, b.class);
        assert!(
            (a.confidence - b.confidence).abs() < 1e-6 && short.iter().zip(&long).all(|(x, y)| (x - y).abs() < 1e-6)
        );
        // On the state itself the long one is far from both prototypes and decides otherwise.
        g.adapt(Head::on_states(&[0.3])).unwrap();
        let c = g.classify(&[10.0, 30.0, 5.0], 0.0, &mut long).unwrap();
        assert!((c.confidence - a.confidence).abs() > 0.01);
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

    #[test]
    fn removing_a_label_reindexes_the_rest() {
        let mut g = gallery();
        g.enroll("lamp", &[0.0, 0.0, 1.0]).unwrap();
        assert_eq!(g.remove("mug"), 2);
        assert_eq!(g.remove("mug"), 0);
        assert_eq!(g.labels().iter().map(|l| l.as_str()).collect::<std::vec::Vec<_>>(), ["chair", "lamp"]);
        g.adapt(Head::on_states(&[0.1])).unwrap();
        assert_eq!(g.classify(&[0.0, 0.0, 1.0], 0.0, &mut [0.0; 2]).unwrap().class, 1);
    }
}
