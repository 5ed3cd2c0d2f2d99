//! The runtime's `no_std` adaptation step is the trainer's inner loop: same head, same numbers.

use candle_core::{Device, Tensor};
use metaview_runtime::gallery::Gallery;
use metaview_trainer::head::adapt;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn gallery_adaptation_equals_the_trainers_head() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (way, shot, dim, steps) in [(5, 1, 64, vec![0.3f32]), (3, 4, 17, vec![0.5, 0.2, 0.1]), (7, 2, 256, vec![])] {
        let labels: Vec<usize> = (0..way).flat_map(|c| std::iter::repeat_n(c, shot)).collect();
        let embeddings: Vec<f32> = (0..labels.len() * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let support = Tensor::from_vec(embeddings.clone(), (labels.len(), dim), &Device::Cpu).unwrap();
        let step_sizes = Tensor::new(steps.as_slice(), &Device::Cpu).unwrap();
        let head = adapt(&support, &labels, way, &step_sizes).unwrap();
        let weight: Vec<Vec<f32>> = head.weight.to_vec2().unwrap();
        let bias: Vec<f32> = head.bias.to_vec1().unwrap();

        let mut gallery: Box<Gallery<32, 256, 8>> = Box::new(Gallery::new(dim));
        for (i, &l) in labels.iter().enumerate() {
            gallery.enroll(&format!("class {l}"), &embeddings[i * dim..(i + 1) * dim]).unwrap();
        }
        gallery.adapt(&steps).unwrap();
        let mut worst = 0f32;
        for c in 0..way {
            let (w, b) = gallery.head_row(c);
            // Relative to the value: f32 sums over 256 values in another order differ in the last bits.
            worst = worst.max((b - bias[c]).abs() / (1.0 + bias[c].abs()));
            for (x, y) in w.iter().zip(&weight[c]) {
                worst = worst.max((x - y).abs() / (1.0 + y.abs()));
            }
        }
        assert!(worst < 1e-6, "{way}-way {shot}-shot, {} steps: max relative diff {worst}", steps.len());

        // And the decisions agree on new embeddings.
        let queries: Vec<f32> = (0..10 * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let q = Tensor::from_vec(queries.clone(), (10, dim), &Device::Cpu).unwrap();
        let reference: Vec<u32> = head.logits(&q).unwrap().argmax(1).unwrap().to_vec1().unwrap();
        let mut scores = vec![0f32; way];
        for (i, &r) in reference.iter().enumerate() {
            let d = gallery.classify(&queries[i * dim..(i + 1) * dim], 0.0, &mut scores).unwrap();
            assert_eq!(d.class, r as usize);
        }
    }
}
