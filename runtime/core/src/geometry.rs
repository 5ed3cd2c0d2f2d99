//! View-grid geometry: the discrete camera poses around an object and the relative moves between them.
//!
//! A [`GridSpec`] is a list of camera elevations (degrees, strictly increasing, within [-90, 90])
//! times a number of azimuths spaced evenly over 360 degrees starting at 0. A [`Pose`] is a pair of
//! indices into that grid. A [`Move`] is a relative step `(d_elevation, d_azimuth)` in grid units;
//! applying it wraps the azimuth around and clamps the elevation at the ends of the list. The set of
//! allowed moves is a [`MoveSet`]: every move within a radius in each axis, `(0, 0)` included (it is
//! also the null "previous move" fed to the model at the first glimpse).
//!
//! Everything here is `Copy`, allocation-free and usable in `no_std`.

use core::fmt;

/// Most elevations a grid may have.
pub const MAX_ELEVATIONS: usize = 16;
/// Most views (elevations x azimuths) a grid may have; the size of a [`ViewSet`].
pub const MAX_VIEWS: usize = 1024;
/// Largest move radius in either axis.
pub const MAX_MOVE_RADIUS: u8 = 7;
/// Most moves a [`MoveSet`] may hold: `(2 * MAX_MOVE_RADIUS + 1)^2`.
pub const MAX_MOVES: usize = (2 * MAX_MOVE_RADIUS as usize + 1) * (2 * MAX_MOVE_RADIUS as usize + 1);

/// Why a grid or move set could not be built, or a pose is not on a grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GridError {
    #[error("a view grid needs at least one elevation")]
    NoElevations,
    #[error("a view grid may have at most {max} elevations, got {got}")]
    TooManyElevations { got: usize, max: usize },
    #[error("a view grid needs at least one azimuth")]
    NoAzimuths,
    #[error("a view grid may have at most {max} views (elevations x azimuths), got {got}")]
    TooManyViews { got: usize, max: usize },
    #[error("elevation #{index} is not a finite angle within [-90, 90] degrees")]
    ElevationOutOfRange { index: usize },
    #[error("elevations must be strictly increasing (elevation #{index} is not above the one before)")]
    ElevationsNotIncreasing { index: usize },
    #[error("grid spec must read ELEVATIONSxAZIMUTHS, e.g. 5x6")]
    Malformed,
    #[error("pose (elevation {elevation}, azimuth {azimuth}) is outside the {elevations}x{azimuths} grid")]
    PoseOutOfGrid { elevation: usize, azimuth: usize, elevations: usize, azimuths: usize },
    #[error("move radius {got} exceeds the maximum {max}")]
    MoveRadiusTooLarge { got: u8, max: u8 },
}

/// A discrete view grid: elevations (degrees) x evenly spaced azimuths.
///
/// The paper's grid is [`GridSpec::PAPER`]: elevations {-60, -30, 0, 30, 60} x 6 azimuths
/// (0, 60, ..., 300 degrees). Turntable photographs use [`GridSpec::TURNTABLE`] (1 x 12).
#[derive(Clone, Copy, PartialEq)]
pub struct GridSpec {
    elevations_deg: [f32; MAX_ELEVATIONS],
    elevation_count: u8,
    azimuth_count: u16,
}

impl GridSpec {
    /// The paper's 5 x 6 grid.
    pub const PAPER: GridSpec = GridSpec::from_parts(&[-60.0, -30.0, 0.0, 30.0, 60.0], 6);
    /// One elevation (0 degrees) x 12 azimuths every 30 degrees: turntable photographs.
    pub const TURNTABLE: GridSpec = GridSpec::from_parts(&[0.0], 12);

    /// Builds a grid from a validated elevation list; for the constants above.
    const fn from_parts(elevations: &[f32], azimuths: u16) -> GridSpec {
        let mut elevations_deg = [0.0; MAX_ELEVATIONS];
        let mut i = 0;
        while i < elevations.len() {
            elevations_deg[i] = elevations[i];
            i += 1;
        }
        GridSpec { elevations_deg, elevation_count: elevations.len() as u8, azimuth_count: azimuths }
    }

    /// A grid with the given elevations (degrees, strictly increasing, within [-90, 90]) and
    /// `azimuths` evenly spaced azimuths starting at 0 degrees.
    pub fn new(elevations_deg: &[f32], azimuths: usize) -> Result<GridSpec, GridError> {
        if elevations_deg.is_empty() {
            return Err(GridError::NoElevations);
        }
        if elevations_deg.len() > MAX_ELEVATIONS {
            return Err(GridError::TooManyElevations { got: elevations_deg.len(), max: MAX_ELEVATIONS });
        }
        if azimuths == 0 {
            return Err(GridError::NoAzimuths);
        }
        let views = elevations_deg.len().saturating_mul(azimuths);
        if views > MAX_VIEWS {
            return Err(GridError::TooManyViews { got: views, max: MAX_VIEWS });
        }
        for (index, &e) in elevations_deg.iter().enumerate() {
            if !e.is_finite() || !(-90.0..=90.0).contains(&e) {
                return Err(GridError::ElevationOutOfRange { index });
            }
            if index > 0 && e <= elevations_deg[index - 1] {
                return Err(GridError::ElevationsNotIncreasing { index });
            }
        }
        Ok(GridSpec::from_parts(elevations_deg, azimuths as u16))
    }

    /// `elevations` evenly spaced over [-60, 60] degrees (a single elevation sits at 0) x
    /// `azimuths` azimuths. `uniform(5, 6)` is [`GridSpec::PAPER`].
    pub fn uniform(elevations: usize, azimuths: usize) -> Result<GridSpec, GridError> {
        if elevations == 0 {
            return Err(GridError::NoElevations);
        }
        if elevations > MAX_ELEVATIONS {
            return Err(GridError::TooManyElevations { got: elevations, max: MAX_ELEVATIONS });
        }
        let mut list = [0.0f32; MAX_ELEVATIONS];
        if elevations > 1 {
            let step = 120.0 / (elevations - 1) as f32;
            for (i, e) in list.iter_mut().take(elevations).enumerate() {
                *e = -60.0 + step * i as f32;
            }
        }
        GridSpec::new(&list[..elevations], azimuths)
    }

    /// Parses `ExA` (e.g. `5x6`, `1x12`) into [`GridSpec::uniform`]`(E, A)`.
    pub fn parse(text: &str) -> Result<GridSpec, GridError> {
        let (e, a) = text.trim().split_once(['x', 'X']).ok_or(GridError::Malformed)?;
        let e: usize = e.trim().parse().map_err(|_| GridError::Malformed)?;
        let a: usize = a.trim().parse().map_err(|_| GridError::Malformed)?;
        GridSpec::uniform(e, a)
    }

    /// Number of elevations (rows of the grid).
    pub const fn elevation_count(&self) -> usize {
        self.elevation_count as usize
    }

    /// Number of azimuths (columns of the grid).
    pub const fn azimuth_count(&self) -> usize {
        self.azimuth_count as usize
    }

    /// Number of views, `elevation_count * azimuth_count`.
    pub const fn view_count(&self) -> usize {
        self.elevation_count() * self.azimuth_count()
    }

    /// The elevations in degrees, lowest first.
    pub fn elevations_deg(&self) -> &[f32] {
        &self.elevations_deg[..self.elevation_count()]
    }

    /// Angular spacing of the azimuths in degrees.
    pub fn azimuth_step_deg(&self) -> f32 {
        360.0 / self.azimuth_count as f32
    }

    /// Camera elevation and azimuth of a pose, in degrees.
    pub fn angles_deg(&self, pose: Pose) -> (f32, f32) {
        (self.elevations_deg[pose.elevation as usize], pose.azimuth as f32 * self.azimuth_step_deg())
    }

    /// The pose at grid indices `(elevation, azimuth)`.
    pub fn pose(&self, elevation: usize, azimuth: usize) -> Result<Pose, GridError> {
        if elevation >= self.elevation_count() || azimuth >= self.azimuth_count() {
            return Err(GridError::PoseOutOfGrid {
                elevation,
                azimuth,
                elevations: self.elevation_count(),
                azimuths: self.azimuth_count(),
            });
        }
        Ok(Pose { elevation: elevation as u8, azimuth: azimuth as u16 })
    }

    /// Whether a pose lies on this grid.
    pub fn contains(&self, pose: Pose) -> bool {
        (pose.elevation as usize) < self.elevation_count() && (pose.azimuth as usize) < self.azimuth_count()
    }

    /// Row-major index of a pose: `elevation * azimuth_count + azimuth`, in `0..view_count()`.
    pub fn view_index(&self, pose: Pose) -> usize {
        pose.elevation as usize * self.azimuth_count() + pose.azimuth as usize
    }

    /// The pose with row-major index `index`, or `None` past the last view.
    pub fn pose_at(&self, index: usize) -> Option<Pose> {
        (index < self.view_count()).then(|| Pose {
            elevation: (index / self.azimuth_count()) as u8,
            azimuth: (index % self.azimuth_count()) as u16,
        })
    }

    /// Every pose of the grid in row-major order.
    pub fn poses(&self) -> impl Iterator<Item = Pose> + '_ {
        (0..self.view_count()).filter_map(|i| self.pose_at(i))
    }

    /// The pose reached by `mv` from `pose`: azimuth wraps modulo the azimuth count, elevation
    /// clamps to the first and last elevation. `pose` must lie on the grid.
    pub fn apply(&self, pose: Pose, mv: Move) -> Pose {
        let rows = self.elevation_count() as i32;
        let cols = self.azimuth_count() as i32;
        let elevation = (pose.elevation as i32 + mv.d_elevation as i32).clamp(0, rows - 1);
        let azimuth = (pose.azimuth as i32 + mv.d_azimuth as i32).rem_euclid(cols);
        Pose { elevation: elevation as u8, azimuth: azimuth as u16 }
    }

    /// The distinct views reachable from `pose` with one move of `moves` (`pose` itself included,
    /// through the null move).
    pub fn reachable(&self, pose: Pose, moves: &MoveSet) -> ViewSet {
        let mut set = ViewSet::new();
        for mv in moves.iter() {
            set.insert(self.view_index(self.apply(pose, mv)));
        }
        set
    }
}

impl Default for GridSpec {
    fn default() -> Self {
        GridSpec::PAPER
    }
}

impl fmt::Debug for GridSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GridSpec")
            .field("elevations_deg", &self.elevations_deg())
            .field("azimuths", &self.azimuth_count)
            .finish()
    }
}

impl fmt::Display for GridSpec {
    /// `ExA` followed by the elevation list, e.g. `5x6 (elevations -60,-30,0,30,60)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{} (elevations ", self.elevation_count, self.azimuth_count)?;
        for (i, e) in self.elevations_deg().iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            write!(f, "{e}")?;
        }
        f.write_str(")")
    }
}

/// A camera pose on a view grid, as grid indices.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Pose {
    /// Index into [`GridSpec::elevations_deg`].
    pub elevation: u8,
    /// Azimuth index; the angle is `azimuth * 360 / azimuth_count` degrees.
    pub azimuth: u16,
}

/// A relative camera move in grid units.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct Move {
    pub d_elevation: i8,
    pub d_azimuth: i8,
}

impl Move {
    /// Staying put; also the "previous move" fed to the model before the first glimpse.
    pub const NULL: Move = Move { d_elevation: 0, d_azimuth: 0 };

    pub const fn new(d_elevation: i8, d_azimuth: i8) -> Move {
        Move { d_elevation, d_azimuth }
    }
}

/// The moves within `elevation_radius` and `azimuth_radius` grid steps, `(0, 0)` included, in a
/// fixed order that defines the one-hot index used by the model: row-major over
/// `d_elevation = -re..=re`, then `d_azimuth = -ra..=ra`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MoveSet {
    elevation_radius: u8,
    azimuth_radius: u8,
}

impl MoveSet {
    /// The paper's move set: radius 2 in each axis, 25 moves.
    pub const PAPER: MoveSet = MoveSet { elevation_radius: 2, azimuth_radius: 2 };

    /// All moves within the given radii (each at most [`MAX_MOVE_RADIUS`]).
    pub const fn new(elevation_radius: u8, azimuth_radius: u8) -> Result<MoveSet, GridError> {
        if elevation_radius > MAX_MOVE_RADIUS {
            return Err(GridError::MoveRadiusTooLarge { got: elevation_radius, max: MAX_MOVE_RADIUS });
        }
        if azimuth_radius > MAX_MOVE_RADIUS {
            return Err(GridError::MoveRadiusTooLarge { got: azimuth_radius, max: MAX_MOVE_RADIUS });
        }
        Ok(MoveSet { elevation_radius, azimuth_radius })
    }

    /// The paper's radius 2 cut down to what the grid can express: no elevation moves on a
    /// single-elevation grid, and no azimuth radius past half the azimuth count (larger moves
    /// would alias smaller ones going the other way).
    pub fn for_grid(grid: &GridSpec) -> MoveSet {
        let re = (grid.elevation_count() - 1).min(2) as u8;
        let ra = (grid.azimuth_count() / 2).min(2) as u8;
        MoveSet { elevation_radius: re, azimuth_radius: ra }
    }

    pub const fn elevation_radius(&self) -> u8 {
        self.elevation_radius
    }

    pub const fn azimuth_radius(&self) -> u8 {
        self.azimuth_radius
    }

    const fn width(&self) -> usize {
        2 * self.azimuth_radius as usize + 1
    }

    /// Number of moves, the length of the one-hot move vector.
    pub const fn len(&self) -> usize {
        (2 * self.elevation_radius as usize + 1) * self.width()
    }

    /// Never true: the null move is always in the set.
    pub const fn is_empty(&self) -> bool {
        false
    }

    /// One-hot index of `mv`, or `None` if it is outside the radii.
    pub fn index(&self, mv: Move) -> Option<usize> {
        let re = self.elevation_radius as i32;
        let ra = self.azimuth_radius as i32;
        let (de, da) = (mv.d_elevation as i32, mv.d_azimuth as i32);
        if de.abs() > re || da.abs() > ra {
            return None;
        }
        Some(((de + re) as usize) * self.width() + (da + ra) as usize)
    }

    /// The move with one-hot index `index`, or `None` past the end.
    pub fn get(&self, index: usize) -> Option<Move> {
        if index >= self.len() {
            return None;
        }
        let de = (index / self.width()) as i32 - self.elevation_radius as i32;
        let da = (index % self.width()) as i32 - self.azimuth_radius as i32;
        Some(Move { d_elevation: de as i8, d_azimuth: da as i8 })
    }

    /// One-hot index of [`Move::NULL`].
    pub fn null_index(&self) -> usize {
        self.elevation_radius as usize * self.width() + self.azimuth_radius as usize
    }

    /// The largest move, used by the LargestMultiView baseline: `(+elevation_radius,
    /// +azimuth_radius)`, clamped at the grid's top elevation when applied.
    pub const fn largest(&self) -> Move {
        Move { d_elevation: self.elevation_radius as i8, d_azimuth: self.azimuth_radius as i8 }
    }

    /// All moves in one-hot index order.
    pub fn iter(&self) -> impl Iterator<Item = Move> + '_ {
        (0..self.len()).filter_map(|i| self.get(i))
    }
}

impl Default for MoveSet {
    fn default() -> Self {
        MoveSet::PAPER
    }
}

/// A set of views of a grid, by row-major view index (see [`GridSpec::view_index`]); a fixed
/// bitset of [`MAX_VIEWS`] bits.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct ViewSet {
    words: [u64; MAX_VIEWS / 64],
}

impl ViewSet {
    pub const fn new() -> ViewSet {
        ViewSet { words: [0; MAX_VIEWS / 64] }
    }

    /// Adds a view; returns whether it was new. Indices at or past [`MAX_VIEWS`] are ignored
    /// (no grid has them) and return `false`.
    pub fn insert(&mut self, view: usize) -> bool {
        if view >= MAX_VIEWS {
            return false;
        }
        let (w, b) = (view / 64, view % 64);
        let new = self.words[w] & (1 << b) == 0;
        self.words[w] |= 1 << b;
        new
    }

    pub fn contains(&self, view: usize) -> bool {
        view < MAX_VIEWS && self.words[view / 64] & (1 << (view % 64)) != 0
    }

    pub fn len(&self) -> usize {
        self.words.iter().map(|w| w.count_ones() as usize).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.words.iter().all(|&w| w == 0)
    }

    /// View indices in increasing order.
    pub fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        (0..MAX_VIEWS).filter(|&v| self.contains(v))
    }
}

impl Default for ViewSet {
    fn default() -> Self {
        ViewSet::new()
    }
}

impl fmt::Debug for ViewSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_set().entries(self.iter()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_grid_is_five_by_six() {
        let g = GridSpec::PAPER;
        assert_eq!(g.elevations_deg(), &[-60.0, -30.0, 0.0, 30.0, 60.0]);
        assert_eq!(g.azimuth_count(), 6);
        assert_eq!(g.view_count(), 30);
        assert_eq!(GridSpec::uniform(5, 6).unwrap(), g);
        assert_eq!(GridSpec::parse("5x6").unwrap(), g);
        assert_eq!(GridSpec::parse("1x12").unwrap(), GridSpec::TURNTABLE);
        assert_eq!(g.angles_deg(g.pose(4, 5).unwrap()), (60.0, 300.0));
    }

    #[test]
    fn bad_grids_are_rejected() {
        assert_eq!(GridSpec::new(&[], 6), Err(GridError::NoElevations));
        assert_eq!(GridSpec::new(&[0.0], 0), Err(GridError::NoAzimuths));
        assert_eq!(GridSpec::new(&[0.0, 0.0], 6), Err(GridError::ElevationsNotIncreasing { index: 1 }));
        assert_eq!(GridSpec::new(&[95.0], 6), Err(GridError::ElevationOutOfRange { index: 0 }));
        assert_eq!(GridSpec::new(&[f32::NAN], 6), Err(GridError::ElevationOutOfRange { index: 0 }));
        assert!(matches!(GridSpec::uniform(16, 65), Err(GridError::TooManyViews { .. })));
        assert!(matches!(GridSpec::uniform(17, 1), Err(GridError::TooManyElevations { .. })));
        for bad in ["", "5", "5x", "x6", "axb", "5x6x7"] {
            assert_eq!(GridSpec::parse(bad), Err(GridError::Malformed), "{bad:?}");
        }
        assert!(matches!(GridSpec::PAPER.pose(5, 0), Err(GridError::PoseOutOfGrid { .. })));
        assert!(MoveSet::new(8, 0).is_err());
    }

    #[test]
    fn paper_move_set() {
        let m = MoveSet::PAPER;
        assert_eq!(m.len(), 25);
        assert_eq!(m.get(m.null_index()), Some(Move::NULL));
        assert_eq!(m.index(Move::new(-2, -2)), Some(0));
        assert_eq!(m.index(Move::new(2, 2)), Some(24));
        assert_eq!(m.index(Move::new(3, 0)), None);
        assert_eq!(m.largest(), Move::new(2, 2));
        assert_eq!(MoveSet::for_grid(&GridSpec::PAPER), MoveSet::PAPER);
        let turntable = MoveSet::for_grid(&GridSpec::TURNTABLE);
        assert_eq!((turntable.elevation_radius(), turntable.azimuth_radius()), (0, 2));
        assert_eq!(turntable.len(), 5);
    }

    #[test]
    fn largest_move_clamps_at_the_top() {
        let g = GridSpec::PAPER;
        let top = g.pose(4, 5).unwrap();
        assert_eq!(g.apply(top, MoveSet::PAPER.largest()), g.pose(4, 1).unwrap());
        let mid = g.pose(2, 0).unwrap();
        assert_eq!(g.apply(mid, MoveSet::PAPER.largest()), g.pose(4, 2).unwrap());
    }

    #[test]
    fn reachable_views_from_the_paper_grid() {
        let g = GridSpec::PAPER;
        // Middle row: all 5 elevations x 5 of the 6 azimuths.
        assert_eq!(g.reachable(g.pose(2, 0).unwrap(), &MoveSet::PAPER).len(), 25);
        // Bottom row: clamping folds d_elevation -1, -2 onto 0: 3 rows x 5 azimuths.
        let bottom = g.reachable(g.pose(0, 3).unwrap(), &MoveSet::PAPER);
        assert_eq!(bottom.len(), 15);
        assert!(bottom.contains(g.view_index(g.pose(2, 1).unwrap())));
        assert!(!bottom.contains(g.view_index(g.pose(3, 3).unwrap())));
        assert!(!bottom.contains(g.view_index(g.pose(0, 0).unwrap())));
    }

    #[test]
    fn view_set_basics() {
        let mut s = ViewSet::new();
        assert!(s.is_empty());
        assert!(s.insert(3));
        assert!(!s.insert(3));
        assert!(s.insert(MAX_VIEWS - 1));
        assert!(!s.insert(MAX_VIEWS));
        assert_eq!(s.len(), 2);
        let mut it = s.iter();
        assert_eq!((it.next(), it.next(), it.next()), (Some(3), Some(MAX_VIEWS - 1), None));
    }

    fn grid_strategy() -> impl Strategy<Value = GridSpec> {
        (1usize..=MAX_ELEVATIONS, 1usize..=64)
            .prop_filter("fits", |(e, a)| e * a <= MAX_VIEWS)
            .prop_map(|(e, a)| GridSpec::uniform(e, a).unwrap())
    }

    fn grid_and_pose() -> impl Strategy<Value = (GridSpec, Pose)> {
        grid_strategy().prop_flat_map(|g| {
            (Just(g), 0..g.elevation_count(), 0..g.azimuth_count()).prop_map(|(g, e, a)| (g, g.pose(e, a).unwrap()))
        })
    }

    proptest! {
        #[test]
        fn every_move_keeps_the_pose_in_the_grid(
            (g, pose) in grid_and_pose(),
            de in -(MAX_MOVE_RADIUS as i8)..=(MAX_MOVE_RADIUS as i8),
            da in -(MAX_MOVE_RADIUS as i8)..=(MAX_MOVE_RADIUS as i8),
        ) {
            let next = g.apply(pose, Move::new(de, da));
            prop_assert!(g.contains(next));
        }

        #[test]
        fn azimuth_arithmetic_is_modular(
            (g, pose) in grid_and_pose(),
            da in -(MAX_MOVE_RADIUS as i8)..=(MAX_MOVE_RADIUS as i8),
            db in -(MAX_MOVE_RADIUS as i8)..=(MAX_MOVE_RADIUS as i8),
        ) {
            let a = g.azimuth_count() as i64;
            let next = g.apply(pose, Move::new(0, da));
            prop_assert_eq!(next.azimuth as i64, (pose.azimuth as i64 + da as i64).rem_euclid(a));
            prop_assert_eq!(next.elevation, pose.elevation);
            // Two azimuth moves compose like their sum, and a move followed by its inverse returns.
            let twice = g.apply(next, Move::new(0, db));
            prop_assert_eq!(twice.azimuth as i64, (pose.azimuth as i64 + da as i64 + db as i64).rem_euclid(a));
            prop_assert_eq!(g.apply(next, Move::new(0, -da)), pose);
        }

        #[test]
        fn elevation_clamps(
            (g, pose) in grid_and_pose(),
            de in -(MAX_MOVE_RADIUS as i8)..=(MAX_MOVE_RADIUS as i8),
        ) {
            let next = g.apply(pose, Move::new(de, 0));
            let want = (pose.elevation as i64 + de as i64).clamp(0, g.elevation_count() as i64 - 1);
            prop_assert_eq!(next.elevation as i64, want);
            prop_assert_eq!(next.azimuth, pose.azimuth);
        }

        #[test]
        fn move_index_round_trips(re in 0..=MAX_MOVE_RADIUS, ra in 0..=MAX_MOVE_RADIUS, i in 0usize..MAX_MOVES) {
            let set = MoveSet::new(re, ra).unwrap();
            prop_assert!(set.len() <= MAX_MOVES);
            match set.get(i) {
                Some(mv) => prop_assert_eq!(set.index(mv), Some(i)),
                None => prop_assert!(i >= set.len()),
            }
            prop_assert_eq!(set.iter().count(), set.len());
            prop_assert_eq!(set.index(Move::NULL), Some(set.null_index()));
        }

        #[test]
        fn view_index_round_trips((g, pose) in grid_and_pose()) {
            let i = g.view_index(pose);
            prop_assert!(i < g.view_count());
            prop_assert_eq!(g.pose_at(i), Some(pose));
        }

        #[test]
        fn reachable_is_exactly_the_image_of_the_move_set((g, pose) in grid_and_pose()) {
            let moves = MoveSet::for_grid(&g);
            let reach = g.reachable(pose, &moves);
            prop_assert!(reach.contains(g.view_index(pose)));
            for v in reach.iter() {
                let target = g.pose_at(v).unwrap();
                prop_assert!(moves.iter().any(|m| g.apply(pose, m) == target));
            }
            for m in moves.iter() {
                prop_assert!(reach.contains(g.view_index(g.apply(pose, m))));
            }
        }
    }
}
