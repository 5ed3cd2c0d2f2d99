//! The run folder's curves as PNG (like the paper's figures 3 and 4): `accuracy.png` (train and
//! meta-validation accuracy, with the validation's 95% interval) and `entropy.png` (the policy's
//! mean entropy on training tasks and the entropy of the validation's first moves), against
//! training tasks, drawn from `metrics.csv`. Text uses the bundled DejaVu Sans font.

use std::path::{Path, PathBuf};
use std::sync::Once;

use metaview_runtime::atomic::write_atomically;
use plotters::prelude::*;

/// Why the run's plots could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: cannot read", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}: not a metrics table", path.display())]
    NotATable { path: PathBuf, source: std::num::ParseFloatError },
    #[error("{}: no rows yet", .0.display())]
    NoRows(PathBuf),
    #[error("metrics.csv lacks `{0}`")]
    MissingColumn(String),
    /// plotters' message (its error type is generic over the backend).
    #[error("{0}")]
    Draw(String),
    #[error("plot buffer")]
    Buffer,
    #[error(transparent)]
    Image(#[from] image::ImageError),
    #[error("{}: cannot write", path.display())]
    Write { path: PathBuf, source: std::io::Error },
}

type Result<T, E = PlotError> = std::result::Result<T, E>;

fn drawing(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        let font: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        // The bundled font is a valid TrueType file; a failure would leave text undrawn, not panic.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, font);
    });
}

/// A named curve of `(tasks, value)` points.
struct Curve {
    name: &'static str,
    points: Vec<(f64, f64)>,
    color: RGBColor,
}

fn column(header: &[&str], rows: &[Vec<f64>], name: &str) -> Result<Vec<(f64, f64)>> {
    let i = header.iter().position(|h| *h == name).ok_or_else(|| PlotError::MissingColumn(name.to_string()))?;
    Ok(rows.iter().map(|r| (r[0], r[i])).collect())
}

fn draw(path: &Path, title: &str, y_label: &str, curves: &[Curve], band: Option<&[(f64, f64, f64)]>) -> Result<()> {
    let (w, h) = (720u32, 420u32);
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let x_max = curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)).fold(1.0, f64::max);
        let values = curves.iter().flat_map(|c| c.points.iter().map(|p| p.1));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let pad = ((hi - lo) * 0.1).max(0.02);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, (lo - pad).max(0.0)..hi + pad)
            .map_err(drawing)?;
        chart
            .configure_mesh()
            .x_label_formatter(&|x| format!("{x:.0}"))
            .x_desc("training tasks")
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(drawing)?;
        if let Some(band) = band {
            let upper: Vec<(f64, f64)> = band.iter().map(|&(x, m, c)| (x, m + c)).collect();
            let lower: Vec<(f64, f64)> = band.iter().rev().map(|&(x, m, c)| (x, m - c)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new([upper, lower].concat(), RGBColor(200, 215, 240).filled())))
                .map_err(drawing)?;
        }
        for c in curves {
            chart
                .draw_series(LineSeries::new(c.points.iter().copied(), c.color.stroke_width(2)))
                .map_err(drawing)?
                .label(c.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.color.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(drawing)?;
        root.present().map_err(drawing)?;
    }
    let image = image::RgbImage::from_raw(w, h, pixels).ok_or(PlotError::Buffer)?;
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(image).write_to(&mut png, image::ImageFormat::Png)?;
    write_atomically(path, png.get_ref()).map_err(|source| PlotError::Write { path: path.to_path_buf(), source })
}

/// Draws `accuracy.png` and `entropy.png` in the run folder `dir` from its `metrics.csv`.
pub fn draw_run_plots(dir: &Path) -> Result<()> {
    register_font();
    let path = dir.join("metrics.csv");
    let bytes = metaview_runtime::limits::read_limited(&path, crate::run::MAX_METRICS_BYTES)
        .map_err(|e| PlotError::Read { path: path.clone(), source: e.into() })?;
    let text = String::from_utf8(bytes).map_err(|e| PlotError::Read {
        path: path.clone(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse::<f64>()).collect::<Result<Vec<_>, _>>())
        .collect::<Result<_, _>>()
        .map_err(|source| PlotError::NotATable { path: path.clone(), source })?;
    if rows.is_empty() {
        return Err(PlotError::NoRows(path));
    }
    let val = column(&header, &rows, "val_accuracy")?;
    let ci = column(&header, &rows, "val_ci95")?;
    let band: Vec<(f64, f64, f64)> = val.iter().zip(&ci).map(|(&(x, m), &(_, c))| (x, m, c)).collect();
    let accuracy = [
        Curve {
            name: "meta-train tasks",
            points: column(&header, &rows, "train_accuracy")?,
            color: RGBColor(220, 110, 40),
        },
        Curve { name: "meta-validation (95% interval)", points: val, color: RGBColor(40, 80, 170) },
    ];
    draw(&dir.join("accuracy.png"), "Accuracy", "query accuracy", &accuracy, Some(&band))?;
    let entropy = [
        Curve {
            name: "policy entropy, training (nats)",
            points: column(&header, &rows, "entropy")?,
            color: RGBColor(40, 140, 70),
        },
        Curve {
            name: "first-move entropy, validation (nats)",
            points: column(&header, &rows, "val_policy_entropy")?,
            color: RGBColor(150, 60, 150),
        },
    ];
    draw(&dir.join("entropy.png"), "Policy entropy", "entropy (nats)", &entropy, None)
}
