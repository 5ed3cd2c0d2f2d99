//! The device path allocates nothing: a glimpse of the native engine, and a whole walk of the
//! device core's loop (engine, selection, camera), under a counting global allocator. One test
//! in its own binary, so no other test allocates meanwhile.

use metaview_core::native::Precision;
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_core::walk::{walk, Camera};
use metaview_core::{Move, Pose};
use metaview_runtime::engine::{native_engine, native_engine_of, PerceptionEngine};
use metaview_runtime::gallery_file::HostGallery;
use metaview_runtime::heap::CountingAllocator;
use metaview_runtime::model_folder::ModelBundle;

#[global_allocator]
static HEAP: CountingAllocator = CountingAllocator::new();

/// A camera that shows a fixed view everywhere.
struct Still<'a> {
    grid: metaview_core::GridSpec,
    pose: Pose,
    view: &'a [f32],
}

impl Camera for Still<'_> {
    type Error = ();
    fn start(&mut self, view: &mut [f32]) -> Result<Pose, ()> {
        view.copy_from_slice(self.view);
        Ok(self.pose)
    }
    fn step(&mut self, mv: Move, view: &mut [f32]) -> Result<Pose, ()> {
        self.pose = self.grid.apply(self.pose, mv);
        self.start(view)
    }
}

#[test]
fn glimpses_walks_and_decisions_allocate_nothing() {
    let bundle = ModelBundle::load(&metaview_tests::shipped_model()).unwrap();
    let mut engine = native_engine(&bundle, None).unwrap();
    let (s, h, m) = (bundle.manifest.image.size, bundle.manifest.hidden, bundle.moves.len());
    let image: Vec<f32> = (0..s * s).map(|i| (i % 17) as f32 / 17.0).collect();
    let (mut view, mut state, mut logits) = (vec![0f32; s * s], vec![0f32; h], vec![0f32; m]);
    let mut gallery = Box::new(HostGallery::new(h));
    let mut scores = vec![0f32; 5];
    let start = bundle.grid.pose(2, 0).unwrap();
    // The f32 engine and its int8 form (the shipped model carries one), each warmed up first
    // (nothing lazily allocated may hide in the first call).
    let mut int8 = native_engine_of(&bundle, Precision::Int8Dense, None).unwrap();
    for (name, engine) in [("native", &mut engine), ("int8", &mut int8)] {
        engine.step(&image, 0, &mut state, &mut logits).unwrap();
        let before = HEAP.stats();
        for i in 0..100 {
            engine.step(&image, i % m, &mut state, &mut logits).unwrap();
        }
        let glimpses = HEAP.stats().since(&before);
        assert_eq!(glimpses.allocations, 0, "100 {name} glimpses allocated {} times", glimpses.allocations);
    }

    let before = HEAP.stats();
    for c in 0..5 {
        let mut camera = Still { grid: bundle.grid, pose: start, view: &image };
        let policy = [MovePolicy::Greedy, MovePolicy::Random, MovePolicy::Largest][c % 3];
        walk(
            &bundle.grid,
            &bundle.moves,
            &WalkSettings::new(policy, bundle.manifest.glimpses),
            &mut engine,
            &mut camera,
            &mut view,
            &mut state,
            &mut logits,
            |n| n / 2,
            |_| {},
        )
        .unwrap();
        let name: heapless::String<8> = heapless::String::try_from(["a", "b", "c", "d", "e"][c]).unwrap();
        gallery.enroll(&name, &state).unwrap();
    }
    gallery.adapt(bundle.head()).unwrap();
    let decision = gallery.classify(&state, metaview_core::gallery::UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
    let walks = HEAP.stats().since(&before);
    assert_eq!(walks.allocations, 0, "5 walks, adaptation and a decision allocated {} times", walks.allocations);
    assert!(decision.confidence > 0.0);

    // The counter does count: one allocation is seen.
    let before = HEAP.stats();
    drop(std::hint::black_box(vec![0u8; 10]));
    assert_eq!(HEAP.stats().since(&before).allocations, 1);
}
