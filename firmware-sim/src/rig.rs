//! The simulated turntable rig: a driver for the runtime's `rig:` source, speaking the rig
//! protocol (`metaview_runtime::source::RigSource`) on stdin and stdout. The world is a mesh
//! rendered at any pose, or the stored views of a dataset object.

use std::io::{BufRead, Write};

use metaview_core::{GridError, GridSpec, Move, Pose};
use metaview_runtime::data::dataset::ViewGridDataset;

use crate::mesh::Mesh;
use crate::render::{render, Camera, RenderOptions};

/// What the rig's camera looks at.
pub enum World {
    /// A prepared mesh (in the unit sphere), rendered on demand.
    Mesh { mesh: Mesh, options: RenderOptions },
    /// One object of a dataset: its stored views.
    Dataset { dataset: ViewGridDataset, object: usize },
}

impl World {
    /// The grayscale frame `(width = height, pixels)` at `pose` of `grid`.
    fn frame(&self, grid: &GridSpec, pose: Pose) -> (u32, Vec<u8>) {
        match self {
            World::Mesh { mesh, options } => {
                let (e, a) = grid.angles_deg(pose);
                (options.size, render(mesh, &Camera::orbit(e, a, options), options))
            }
            World::Dataset { dataset, object } => (dataset.image_size() as u32, dataset.view(*object, pose).to_vec()),
        }
    }
}

/// Why the simulated rig stopped, or could not start.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("frame size")]
    FrameSize,
    #[error(transparent)]
    Image(#[from] image::ImageError),
    /// The protocol's input or output failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("--start `{0}`: expected E,A")]
    StartFormat(String),
    #[error("--start `{0}`: expected E,A grid indices")]
    StartIndices(String),
    #[error("--start `{text}`")]
    StartPose { text: String, source: GridError },
}

type Result<T, E = RigError> = std::result::Result<T, E>;

fn png(size: u32, pixels: Vec<u8>) -> Result<Vec<u8>> {
    let image = image::GrayImage::from_raw(size, size, pixels).ok_or(RigError::FrameSize)?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma8(image).write_to(&mut bytes, image::ImageFormat::Png)?;
    Ok(bytes.into_inner())
}

/// Serves the rig protocol on `input`/`output` until `QUIT` or the end of input.
pub fn serve(world: &World, grid: GridSpec, start: Pose, input: impl BufRead, mut output: impl Write) -> Result<()> {
    writeln!(output, "METAVIEW-RIG 1 {}x{}", grid.elevation_count(), grid.azimuth_count())?;
    output.flush()?;
    let mut pose = start;
    for line in input.lines() {
        let line = line?;
        let request: Vec<&str> = line.split_whitespace().collect();
        match request.as_slice() {
            ["QUIT"] => return Ok(()),
            ["CAPTURE"] => {}
            ["MOVE", de, da] => match (de.parse::<i8>(), da.parse::<i8>()) {
                (Ok(de), Ok(da)) => pose = grid.apply(pose, Move::new(de, da)),
                _ => {
                    writeln!(output, "ERROR bad move `{line}`")?;
                    output.flush()?;
                    continue;
                }
            },
            _ => {
                writeln!(output, "ERROR unknown request `{line}`")?;
                output.flush()?;
                continue;
            }
        }
        let (size, pixels) = world.frame(&grid, pose);
        let bytes = png(size, pixels)?;
        writeln!(output, "FRAME {} {} {}", pose.elevation, pose.azimuth, bytes.len())?;
        output.write_all(&bytes)?;
        output.flush()?;
    }
    Ok(())
}

/// Parses `E,A` grid indices into a pose of `grid`.
pub fn parse_start(grid: &GridSpec, text: &str) -> Result<Pose> {
    let Some((e, a)) = text.split_once(',') else { return Err(RigError::StartFormat(text.to_string())) };
    let (e, a) = (e.trim().parse::<usize>(), a.trim().parse::<usize>());
    match (e, a) {
        (Ok(e), Ok(a)) => grid.pose(e, a).map_err(|source| RigError::StartPose { text: text.to_string(), source }),
        _ => Err(RigError::StartIndices(text.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural::procedural_object;

    #[test]
    fn answers_moves_with_frames_at_the_new_pose() {
        let mut mesh = procedural_object(3, 0);
        mesh.prepare(crate::mesh::Alignment::None).unwrap();
        let world = World::Mesh { mesh, options: RenderOptions { size: 16, ..Default::default() } };
        let grid = GridSpec::PAPER;
        let input = b"CAPTURE\nMOVE 1 -1\nJUMP\nMOVE x 0\nMOVE 9 0\nQUIT\nCAPTURE\n".as_slice();
        let mut out = Vec::new();
        serve(&world, grid, grid.pose(2, 0).unwrap(), input, &mut out).unwrap();
        // Header lines, skipping each frame's bytes.
        let mut headers = Vec::new();
        let mut rest = out.as_slice();
        while let Some(end) = rest.iter().position(|&b| b == b'\n') {
            let line = String::from_utf8(rest[..end].to_vec()).unwrap();
            rest = &rest[end + 1..];
            if let Some(n) = line.strip_prefix("FRAME ").and_then(|f| f.rsplit(' ').next()) {
                let n: usize = n.parse().unwrap();
                assert!(image::load_from_memory(&rest[..n]).is_ok(), "a decodable frame");
                rest = &rest[n..];
            }
            headers.push(line);
        }
        assert_eq!(headers[0], "METAVIEW-RIG 1 5x6");
        assert!(headers[1].starts_with("FRAME 2 0 "));
        assert!(headers[2].starts_with("FRAME 3 5 "), "azimuth wraps: {}", headers[2]);
        assert!(headers[3].starts_with("ERROR unknown request"));
        assert!(headers[4].starts_with("ERROR bad move"));
        assert!(headers[5].starts_with("FRAME 4 5 "), "elevation clamps: {}", headers[5]);
        assert_eq!(headers.len(), 6, "nothing after QUIT");
    }
}
