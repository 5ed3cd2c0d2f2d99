//! The run folder's curves as PNG (like the paper's figures 3 and 4): `accuracy.png` (train and
//! meta-validation accuracy, with the validation's 95% interval) and `entropy.png` (the policy's
//! mean entropy on training tasks and the entropy of the validation's first moves), against
//! training tasks, drawn from `metrics.csv`. Text uses the bundled DejaVu Sans font.

use std::path::Path;
use std::sync::Once;

use anyhow::{bail, Context, Result};
use metaview_runtime::atomic::write_atomically;
use plotters::prelude::*;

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
    let i = header.iter().position(|h| *h == name).with_context(|| format!("metrics.csv lacks `{name}`"))?;
    Ok(rows.iter().map(|r| (r[0], r[i])).collect())
}

fn draw(path: &Path, title: &str, y_label: &str, curves: &[Curve], band: Option<&[(f64, f64, f64)]>) -> Result<()> {
    let (w, h) = (720u32, 420u32);
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let x_max = curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)).fold(1.0, f64::max);
        let values = curves.iter().flat_map(|c| c.points.iter().map(|p| p.1));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let pad = ((hi - lo) * 0.1).max(0.02);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max, (lo - pad).max(0.0)..hi + pad)?;
        chart
            .configure_mesh()
            .x_label_formatter(&|x| format!("{x:.0}"))
            .x_desc("training tasks")
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .draw()?;
        if let Some(band) = band {
            let upper: Vec<(f64, f64)> = band.iter().map(|&(x, m, c)| (x, m + c)).collect();
            let lower: Vec<(f64, f64)> = band.iter().rev().map(|&(x, m, c)| (x, m - c)).collect();
            chart.draw_series(std::iter::once(Polygon::new(
                [upper, lower].concat(),
                RGBColor(200, 215, 240).filled(),
            )))?;
        }
        for c in curves {
            chart
                .draw_series(LineSeries::new(c.points.iter().copied(), c.color.stroke_width(2)))?
                .label(c.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.color.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        root.present()?;
    }
    let image = image::RgbImage::from_raw(w, h, pixels).context("plot buffer")?;
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(image).write_to(&mut png, image::ImageFormat::Png)?;
    write_atomically(path, png.get_ref()).with_context(|| format!("{}: cannot write", path.display()))
}

/// Draws `accuracy.png` and `entropy.png` in the run folder `dir` from its `metrics.csv`.
pub fn draw_run_plots(dir: &Path) -> Result<()> {
    register_font();
    let path = dir.join("metrics.csv");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse::<f64>()).collect::<Result<Vec<_>, _>>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a metrics table", path.display()))?;
    if rows.is_empty() {
        bail!("{}: no rows yet", path.display());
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
