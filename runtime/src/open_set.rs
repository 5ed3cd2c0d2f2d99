//! Open-set recognition: how well a decision's confidence (the largest softmax probability over
//! the gallery's labels) tells enrolled objects from objects that are in no gallery, and the
//! threshold (the manifest's `unknown_below`) that holds a given false-accept rate.
//!
//! A known query is *accepted* when its confidence is at least the threshold, and *right* when it
//! is accepted under its own label; an unknown query is a *false accept* when it is accepted at
//! all.

use serde::Serialize;

/// Confidences of known queries (with whether their closest label is theirs) and of unknown
/// queries; and, for comparison, each query's [`nearest_support_cosine`] (`known_cosine`,
/// `unknown_cosine`, in the same order).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OpenSetScores {
    pub known: Vec<(f32, bool)>,
    pub unknown: Vec<f32>,
    pub known_cosine: Vec<f32>,
    pub unknown_cosine: Vec<f32>,
}

/// The largest cosine similarity between `embedding` and any of `supports` (the enrolled
/// embeddings): an open-set score that looks at the embedding itself, where the confidence
/// looks only at how the labels compare with one another.
pub fn nearest_support_cosine<'a>(embedding: &[f32], supports: impl IntoIterator<Item = &'a [f32]>) -> f32 {
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let n = norm(embedding);
    supports
        .into_iter()
        .map(|s| s.iter().zip(embedding).map(|(a, b)| a * b).sum::<f32>() / (norm(s) * n).max(f32::MIN_POSITIVE))
        .fold(f32::NEG_INFINITY, f32::max)
}

/// What an open-set evaluation reports; rates and accuracies as fractions.
#[derive(Clone, Debug, Serialize)]
pub struct OpenSetReport {
    /// Unknown classes per task, and the queries of each kind in all.
    pub unknown_classes: usize,
    pub known_queries: usize,
    pub unknown_queries: usize,
    /// Area under the ROC curve of known (positive) against unknown, by confidence.
    pub auroc: f64,
    /// The same by the nearest support's cosine similarity instead (for comparison: the model
    /// decides by confidence).
    pub auroc_nearest_support_cosine: f64,
    /// Accuracy on known queries with no threshold (the closed-set accuracy, per query).
    pub closed_accuracy: f64,
    /// At the model's threshold: the threshold, known accuracy and false-accept rate.
    pub threshold: f32,
    pub known_accuracy: f64,
    pub false_accept_rate: f64,
    /// The lowest threshold with at most a 10 % false-accept rate on these queries, and the
    /// known accuracy there.
    pub threshold_at_10pct: f32,
    pub known_accuracy_at_10pct: f64,
}

impl OpenSetScores {
    /// The probability that a random known query is more confident than a random unknown one
    /// (ties count half): the area under the ROC curve. NaN when either side is empty.
    pub fn auroc(&self) -> f64 {
        let known: Vec<f32> = self.known.iter().map(|k| k.0).collect();
        auroc(&known, &self.unknown)
    }

    /// [`OpenSetScores::auroc`] by the nearest support's cosine similarity.
    pub fn auroc_nearest_support_cosine(&self) -> f64 {
        auroc(&self.known_cosine, &self.unknown_cosine)
    }

    /// The fraction of unknown queries accepted at `threshold`.
    pub fn false_accept_rate(&self, threshold: f32) -> f64 {
        self.unknown.iter().filter(|&&c| c >= threshold).count() as f64 / self.unknown.len().max(1) as f64
    }

    /// The fraction of known queries accepted under their own label at `threshold`.
    pub fn known_accuracy(&self, threshold: f32) -> f64 {
        self.known.iter().filter(|&&(c, right)| right && c >= threshold).count() as f64 / self.known.len().max(1) as f64
    }

    /// The lowest threshold at which at most `rate` of the unknown queries are accepted (0 when
    /// every one may be), at most 1 (a confidence of 1 is accepted at any threshold: when unknown
    /// queries reach it, more than `rate` of them may be accepted, as the report then says).
    pub fn threshold_for(&self, rate: f64) -> f32 {
        let mut unknown = self.unknown.clone();
        unknown.sort_by(|a, b| b.total_cmp(a));
        let allowed = (rate * unknown.len() as f64).floor() as usize;
        match unknown.get(allowed) {
            // Reject this one and every one below it: accepted are those strictly above.
            Some(&u) => u.next_up().min(1.0),
            None => 0.0,
        }
    }

    /// The ROC curve: `(false-accept rate, fraction of known queries accepted)` at every distinct
    /// confidence, from the strictest threshold to none.
    pub fn roc(&self) -> Vec<(f64, f64)> {
        let mut thresholds: Vec<f32> = self.known.iter().map(|k| k.0).chain(self.unknown.iter().copied()).collect();
        thresholds.sort_by(|a, b| b.total_cmp(a));
        thresholds.dedup();
        let accepted = |t: f32| self.known.iter().filter(|k| k.0 >= t).count() as f64 / self.known.len().max(1) as f64;
        let mut curve = vec![(0.0, 0.0)];
        curve.extend(thresholds.iter().map(|&t| (self.false_accept_rate(t), accepted(t))));
        curve
    }

    /// The report at the model's `threshold`.
    pub fn report(&self, unknown_classes: usize, threshold: f32) -> OpenSetReport {
        let at_10 = self.threshold_for(0.10);
        OpenSetReport {
            unknown_classes,
            known_queries: self.known.len(),
            unknown_queries: self.unknown.len(),
            auroc: self.auroc(),
            auroc_nearest_support_cosine: self.auroc_nearest_support_cosine(),
            closed_accuracy: self.known_accuracy(0.0),
            threshold,
            known_accuracy: self.known_accuracy(threshold),
            false_accept_rate: self.false_accept_rate(threshold),
            threshold_at_10pct: at_10,
            known_accuracy_at_10pct: self.known_accuracy(at_10),
        }
    }
}

/// The probability that a random `known` score is above a random `unknown` one, ties counting
/// half; NaN when either is empty.
fn auroc(known: &[f32], unknown: &[f32]) -> f64 {
    if known.is_empty() || unknown.is_empty() {
        return f64::NAN;
    }
    let mut unknown = unknown.to_vec();
    unknown.sort_by(f32::total_cmp);
    let mut wins = 0.0;
    for &c in known {
        let below = unknown.partition_point(|&u| u < c);
        let equal = unknown.partition_point(|&u| u <= c) - below;
        wins += below as f64 + 0.5 * equal as f64;
    }
    wins / (known.len() as f64 * unknown.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Four known queries (three right) and four unknown ones, with hand-counted answers.
    fn constructed() -> OpenSetScores {
        OpenSetScores {
            known: vec![(0.9, true), (0.8, true), (0.6, false), (0.4, true)],
            unknown: vec![0.7, 0.5, 0.4, 0.2],
            ..Default::default()
        }
    }

    #[test]
    fn counts_a_constructed_case_by_hand() {
        let s = constructed();
        // Known 0.9 and 0.8 beat all 4 unknowns; 0.6 beats 0.5, 0.4, 0.2 (3); 0.4 beats 0.2 and
        // ties 0.4 (1.5): (4 + 4 + 3 + 1.5) / 16.
        assert!((s.auroc() - 12.5 / 16.0).abs() < 1e-12);
        assert_eq!(s.false_accept_rate(0.5), 0.5);
        assert_eq!(s.known_accuracy(0.5), 0.5, "0.9 and 0.8 are right and accepted; 0.6 is wrong");
        assert_eq!(s.known_accuracy(0.0), 0.75);
        // At most 25 % of 4 unknowns: one may pass, so 0.5 must not.
        let t = s.threshold_for(0.25);
        assert!(t > 0.5 && t <= 0.7, "{t}");
        assert_eq!(s.false_accept_rate(t), 0.25);
        assert_eq!(s.threshold_for(1.0), 0.0);
        assert!(s.threshold_for(0.0) > 0.7);
        assert_eq!(s.false_accept_rate(s.threshold_for(0.0)), 0.0);
        let roc = s.roc();
        assert_eq!(roc.first(), Some(&(0.0, 0.0)));
        assert_eq!(roc.last(), Some(&(1.0, 1.0)));
        assert!(roc.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1), "{roc:?}");
    }

    #[test]
    fn perfect_and_useless_scores() {
        let perfect =
            OpenSetScores { known: vec![(0.9, true), (0.8, true)], unknown: vec![0.3, 0.1], ..Default::default() };
        assert_eq!(perfect.auroc(), 1.0);
        let useless = OpenSetScores { known: vec![(0.5, true); 3], unknown: vec![0.5; 2], ..Default::default() };
        assert_eq!(useless.auroc(), 0.5);
        assert!(OpenSetScores::default().auroc().is_nan());
    }

    #[test]
    fn nearest_support_cosine_takes_the_closest_direction() {
        let supports: [&[f32]; 2] = [&[1.0, 0.0], &[0.0, 2.0]];
        assert!((nearest_support_cosine(&[3.0, 0.1], supports) - 0.99944).abs() < 1e-4);
        assert!((nearest_support_cosine(&[-1.0, -1.0], supports) + std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-4);
    }
}
