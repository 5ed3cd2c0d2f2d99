//! The runtime's `no_std` adaptation step is the trainer's inner loop: same head, same numbers.

use candle_core::{Device, Tensor};
use metaview_core::gallery::{Embedding, Gallery, Head};
use metaview_trainer::head::{adapt, HeadInput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn gallery_adaptation_equals_the_trainers_head() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let cases = [(5, 1, 64, vec![0.3f32]), (3, 4, 17, vec![0.5, 0.2, 0.1]), (7, 2, 256, vec![])];
    let rules = [(HeadInput::State, Embedding::State), {
        let scale = Tensor::new(&[2.2f32], &Device::Cpu).unwrap();
        (HeadInput::Normalised(scale), Embedding::Normalised { scale: 2.2 })
    }];
    for ((way, shot, dim, steps), (input, rule)) in cases.iter().flat_map(|c| rules.iter().map(move |r| (c, r))) {
        let (way, shot, dim) = (*way, *shot, *dim);
        let labels: Vec<usize> = (0..way).flat_map(|c| std::iter::repeat_n(c, shot)).collect();
        let embeddings: Vec<f32> = (0..labels.len() * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let support = Tensor::from_vec(embeddings.clone(), (labels.len(), dim), &Device::Cpu).unwrap();
        let step_sizes = Tensor::new(steps.as_slice(), &Device::Cpu).unwrap();
        let head = adapt(&support, &labels, way, &step_sizes, input).unwrap();
        let weight: Vec<Vec<f32>> = head.weight.to_vec2().unwrap();
        let bias: Vec<f32> = head.bias.to_vec1().unwrap();

        let mut gallery: Box<Gallery<32, 256, 8>> = Box::new(Gallery::new(dim));
        for (i, &l) in labels.iter().enumerate() {
            gallery.enroll(&format!("class {l}"), &embeddings[i * dim..(i + 1) * dim]).unwrap();
        }
        gallery.adapt(Head::new(steps, *rule)).unwrap();
        let mut worst = 0f32;
        for c in 0..way {
            let (w, b) = gallery.head_row(c);
            // Relative to the value: f32 sums over 256 values in another order differ in the last bits.
            worst = worst.max((b - bias[c]).abs() / (1.0 + bias[c].abs()));
            for (x, y) in w.iter().zip(&weight[c]) {
                worst = worst.max((x - y).abs() / (1.0 + y.abs()));
            }
        }
        assert!(worst < 1e-6, "{rule:?} {way}-way {shot}-shot, {} steps: max relative diff {worst}", steps.len());

        // And the probabilities agree on new states (of varied lengths: the normalised rule
        // must ignore them).
        let queries: Vec<f32> = (0..10 * dim).map(|i| rng.random_range(-1.0f32..1.0) * (1 + i / dim) as f32).collect();
        let q = Tensor::from_vec(queries.clone(), (10, dim), &Device::Cpu).unwrap();
        let logits = head.logits(&q).unwrap();
        let exp = logits.broadcast_sub(&logits.max_keepdim(1).unwrap()).unwrap().exp().unwrap();
        let reference: Vec<Vec<f32>> = exp.broadcast_div(&exp.sum_keepdim(1).unwrap()).unwrap().to_vec2().unwrap();
        let mut scores = vec![0f32; way];
        for (i, r) in reference.iter().enumerate() {
            gallery
                .classify(
                    &queries[i * dim..(i + 1) * dim],
                    metaview_core::gallery::UnknownRule::ACCEPT_ALL,
                    &mut scores,
                )
                .unwrap();
            for (p, e) in scores.iter().zip(r) {
                assert!((p - e).abs() < 1e-5, "{rule:?}: {scores:?} against {r:?}");
            }
        }
    }
}
