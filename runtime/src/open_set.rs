//! Open-set recognition: how well a decision's open-set score tells enrolled objects from
//! objects that are in no gallery, and the threshold (the manifest's `unknown_below`) that holds
//! a given false-accept rate. The score is the manifest's `unknown_score` ([`OpenSetScore`]): the
//! confidence (the largest softmax probability over the gallery's labels), or the nearest
//! enrolled object's cosine similarity.
//!
//! A known query is *accepted* when its score is at least the threshold, and *right* when it is
//! accepted under its own label; an unknown query is a *false accept* when it is accepted at all.

use metaview_core::gallery::{Decision, OpenSetScore, UnknownRule};
use serde::Serialize;

/// The decisions of known queries (with whether their closest label is theirs) and of unknown
/// queries: each decision carries every [`OpenSetScore`], so one evaluation reports them all.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OpenSetScores {
    pub known: Vec<(Decision, bool)>,
    pub unknown: Vec<Decision>,
}

/// What an open-set evaluation reports; rates and accuracies as fractions.
#[derive(Clone, Debug, Serialize)]
pub struct OpenSetReport {
    /// Unknown classes per task, and the queries of each kind in all.
    pub unknown_classes: usize,
    pub known_queries: usize,
    pub unknown_queries: usize,
    /// The score the model thresholds (`unknown_score` of its manifest).
    pub score: &'static str,
    /// Area under the ROC curve of known (positive) against unknown, by that score.
    pub auroc: f64,
    /// The same by each score.
    pub auroc_confidence: f64,
    pub auroc_nearest_support_cosine: f64,
    /// Accuracy on known queries with no threshold (the closed-set accuracy, per query).
    pub closed_accuracy: f64,
    /// At the model's threshold: the threshold, known accuracy and false-accept rate.
    pub threshold: f32,
    pub known_accuracy: f64,
    pub false_accept_rate: f64,
    /// The lowest threshold of the model's score with at most a 10 % false-accept rate on these
    /// queries, and the known accuracy there.
    pub threshold_at_10pct: f32,
    pub known_accuracy_at_10pct: f64,
}

impl OpenSetScores {
    /// The probability that a random known query scores above a random unknown one by `score`
    /// (ties count half): the area under the ROC curve. NaN when either side is empty.
    pub fn auroc(&self, score: OpenSetScore) -> f64 {
        let known: Vec<f32> = self.known.iter().map(|k| k.0.score(score)).collect();
        let unknown: Vec<f32> = self.unknown.iter().map(|d| d.score(score)).collect();
        auroc(&known, &unknown)
    }

    /// The fraction of unknown queries accepted by `rule`.
    pub fn false_accept_rate(&self, rule: UnknownRule) -> f64 {
        let accepted = self.unknown.iter().filter(|d| d.score(rule.score) >= rule.below).count();
        accepted as f64 / self.unknown.len().max(1) as f64
    }

    /// The fraction of known queries accepted by `rule` under their own label.
    pub fn known_accuracy(&self, rule: UnknownRule) -> f64 {
        let right = self.known.iter().filter(|(d, right)| *right && d.score(rule.score) >= rule.below).count();
        right as f64 / self.known.len().max(1) as f64
    }

    /// The rule by `score` with the lowest threshold at which at most `rate` of the unknown
    /// queries are accepted (the score's lowest value when every one may be), at most 1 (a score
    /// of 1 is accepted at any threshold: when unknown queries reach it, more than `rate` of them
    /// may be accepted, as the report then says).
    pub fn rule_for(&self, score: OpenSetScore, rate: f64) -> UnknownRule {
        let mut unknown: Vec<f32> = self.unknown.iter().map(|d| d.score(score)).collect();
        unknown.sort_by(|a, b| b.total_cmp(a));
        let allowed = (rate * unknown.len() as f64).floor() as usize;
        let below = match unknown.get(allowed) {
            // Reject this one and every one below it: accepted are those strictly above.
            Some(&u) => u.next_up().min(1.0),
            None => score.range().0,
        };
        UnknownRule { score, below }
    }

    /// The ROC curve by `score`: `(false-accept rate, fraction of known queries accepted)` at
    /// every distinct value, from the strictest threshold to none.
    pub fn roc(&self, score: OpenSetScore) -> Vec<(f64, f64)> {
        let mut thresholds: Vec<f32> =
            self.known.iter().map(|k| k.0.score(score)).chain(self.unknown.iter().map(|d| d.score(score))).collect();
        thresholds.sort_by(|a, b| b.total_cmp(a));
        thresholds.dedup();
        let accepted = |t: f32| {
            self.known.iter().filter(|k| k.0.score(score) >= t).count() as f64 / self.known.len().max(1) as f64
        };
        let mut curve = vec![(0.0, 0.0)];
        curve
            .extend(thresholds.iter().map(|&t| (self.false_accept_rate(UnknownRule { score, below: t }), accepted(t))));
        curve
    }

    /// The report at the model's `rule`.
    pub fn report(&self, unknown_classes: usize, rule: UnknownRule) -> OpenSetReport {
        let at_10 = self.rule_for(rule.score, 0.10);
        let everything = UnknownRule { score: rule.score, below: rule.score.range().0 };
        OpenSetReport {
            unknown_classes,
            known_queries: self.known.len(),
            unknown_queries: self.unknown.len(),
            score: rule.score.name(),
            auroc: self.auroc(rule.score),
            auroc_confidence: self.auroc(OpenSetScore::Confidence),
            auroc_nearest_support_cosine: self.auroc(OpenSetScore::SupportCosine),
            closed_accuracy: self.known_accuracy(everything),
            threshold: rule.below,
            known_accuracy: self.known_accuracy(rule),
            false_accept_rate: self.false_accept_rate(rule),
            threshold_at_10pct: at_10.below,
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

    /// A decision of confidence `c` whose support cosine is `1 - c` (the scores disagree).
    fn at(c: f32) -> Decision {
        Decision { class: 0, confidence: c, support_cosine: 1.0 - c, known: true }
    }

    /// Four known queries (three right) and four unknown ones, with hand-counted answers.
    fn constructed() -> OpenSetScores {
        OpenSetScores {
            known: vec![(at(0.9), true), (at(0.8), true), (at(0.6), false), (at(0.4), true)],
            unknown: vec![at(0.7), at(0.5), at(0.4), at(0.2)],
        }
    }

    #[test]
    fn counts_a_constructed_case_by_hand() {
        let s = constructed();
        let by = UnknownRule::confidence;
        let confidence = OpenSetScore::Confidence;
        // Known 0.9 and 0.8 beat all 4 unknowns; 0.6 beats 0.5, 0.4, 0.2 (3); 0.4 beats 0.2 and
        // ties 0.4 (1.5): (4 + 4 + 3 + 1.5) / 16.
        assert!((s.auroc(confidence) - 12.5 / 16.0).abs() < 1e-12);
        // The cosine ranks every pair the other way round: 1 - 12.5 / 16.
        assert!((s.auroc(OpenSetScore::SupportCosine) - 3.5 / 16.0).abs() < 1e-12);
        assert_eq!(s.false_accept_rate(by(0.5)), 0.5);
        assert_eq!(s.known_accuracy(by(0.5)), 0.5, "0.9 and 0.8 are right and accepted; 0.6 is wrong");
        assert_eq!(s.known_accuracy(by(0.0)), 0.75);
        // At most 25 % of 4 unknowns: one may pass, so 0.5 must not.
        let t = s.rule_for(confidence, 0.25);
        assert!(t.below > 0.5 && t.below <= 0.7, "{t:?}");
        assert_eq!(s.false_accept_rate(t), 0.25);
        assert_eq!(s.rule_for(confidence, 1.0).below, 0.0);
        assert_eq!(s.rule_for(OpenSetScore::SupportCosine, 1.0).below, -1.0);
        assert!(s.rule_for(confidence, 0.0).below > 0.7);
        assert_eq!(s.false_accept_rate(s.rule_for(confidence, 0.0)), 0.0);
        let roc = s.roc(confidence);
        assert_eq!(roc.first(), Some(&(0.0, 0.0)));
        assert_eq!(roc.last(), Some(&(1.0, 1.0)));
        assert!(roc.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1), "{roc:?}");
        let report = s.report(1, UnknownRule { score: OpenSetScore::SupportCosine, below: 0.45 });
        assert_eq!((report.score, report.auroc), ("support-cosine", report.auroc_nearest_support_cosine));
        // Cosines of the known: 0.1, 0.2, 0.4, 0.6; at 0.45 only the last (right) is accepted.
        assert_eq!((report.known_accuracy, report.closed_accuracy), (0.25, 0.75));
    }

    #[test]
    fn perfect_and_useless_scores() {
        let perfect = OpenSetScores { known: vec![(at(0.9), true), (at(0.8), true)], unknown: vec![at(0.3), at(0.1)] };
        assert_eq!(perfect.auroc(OpenSetScore::Confidence), 1.0);
        assert_eq!(perfect.auroc(OpenSetScore::SupportCosine), 0.0);
        let useless = OpenSetScores { known: vec![(at(0.5), true); 3], unknown: vec![at(0.5); 2] };
        assert_eq!(useless.auroc(OpenSetScore::Confidence), 0.5);
        assert!(OpenSetScores::default().auroc(OpenSetScore::Confidence).is_nan());
    }
}
