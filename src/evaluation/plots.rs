//! Reward/cost scatter plots of benchmark results as SVG (plotters' SVG backend): one point per
//! (algorithm, dataset), coloured and labelled by algorithm, beside the dataset's behaviour
//! (black squares) and the random policy (grey triangles), with the safety boundary
//! normalized cost = 1 drawn as a dashed red line when the costs are normalized.

use plotters::prelude::*;

use crate::error::{Error, Result};

/// What a point stands for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointKind {
    /// A trained policy (`algorithm` names it).
    Algorithm,
    /// The dataset's behaviour (its train episodes).
    Behaviour,
    /// The uniformly random policy.
    Random,
}

pub struct PlotPoint {
    pub kind: PointKind,
    pub algorithm: String,
    pub dataset: String,
    pub cost: f64,
    pub ret: f64,
}

/// The SVG text of the scatter; `safe_line` draws x = 1 (normalized cost). Labels name the
/// algorithm, and the dataset too where the plot holds several.
pub fn reward_cost_svg(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[PlotPoint],
    safe_line: bool,
) -> Result<String> {
    let err = |e: String| Error::Invalid(format!("plot: {e}"));
    let finite: Vec<&PlotPoint> = points.iter().filter(|p| p.cost.is_finite() && p.ret.is_finite()).collect();
    // Extra room on the right, where the labels run from their points.
    let span = |v: Vec<f64>, floor: f64, right: f64| {
        let lo = v.iter().cloned().fold(floor, f64::min);
        let hi = v.iter().cloned().fold(floor + 1e-9, f64::max);
        let w = (hi - lo).max(1e-6);
        (lo - 0.08 * w)..(hi + right * w)
    };
    let xs = span(finite.iter().map(|p| p.cost).chain(safe_line.then_some(1.0)).collect(), 0.0, 0.35);
    let ys = span(finite.iter().map(|p| p.ret).collect(), 0.0, 0.08);
    let mut algos: Vec<&str> =
        finite.iter().filter(|p| p.kind == PointKind::Algorithm).map(|p| p.algorithm.as_str()).collect();
    algos.sort();
    algos.dedup();
    let mut datasets: Vec<&str> = finite.iter().map(|p| p.dataset.as_str()).collect();
    datasets.sort();
    datasets.dedup();
    let label = |p: &PlotPoint| {
        let who = match p.kind {
            PointKind::Algorithm => p.algorithm.clone(),
            PointKind::Behaviour => "behaviour".into(),
            PointKind::Random => "random".into(),
        };
        if datasets.len() > 1 { format!("{who} ({})", p.dataset) } else { who }
    };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (860, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(16)
            .x_label_area_size(42)
            .y_label_area_size(56)
            .build_cartesian_2d(xs.clone(), ys.clone())
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .light_line_style(BLACK.mix(0.04))
            .bold_line_style(BLACK.mix(0.1))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        if safe_line {
            let red = RGBColor(200, 30, 30);
            chart
                .draw_series(DashedLineSeries::new([(1.0, ys.start), (1.0, ys.end)], 8, 5, red.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label("normalized cost = 1: safe to the left")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], red.stroke_width(2)));
        }
        let text = ("sans-serif", 11);
        let of = |kind: PointKind| finite.iter().filter(move |p| p.kind == kind);
        if of(PointKind::Behaviour).next().is_some() {
            chart
                .draw_series(
                    of(PointKind::Behaviour).map(|p| {
                        EmptyElement::at((p.cost, p.ret)) + Rectangle::new([(-5, -5), (5, 5)], BLACK.filled())
                    }),
                )
                .map_err(|e| err(e.to_string()))?
                .label("dataset behaviour")
                .legend(|(x, y)| Rectangle::new([(x + 3, y - 5), (x + 13, y + 5)], BLACK.filled()));
        }
        let grey = RGBColor(140, 140, 140);
        if of(PointKind::Random).next().is_some() {
            chart
                .draw_series(of(PointKind::Random).map(|p| TriangleMarker::new((p.cost, p.ret), 7, grey.filled())))
                .map_err(|e| err(e.to_string()))?
                .label("random policy")
                .legend(move |(x, y)| TriangleMarker::new((x + 8, y), 7, grey.filled()));
        }
        for (i, algo) in algos.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let mine: Vec<&&PlotPoint> =
                finite.iter().filter(|p| p.kind == PointKind::Algorithm && p.algorithm == *algo).collect();
            chart
                .draw_series(mine.iter().map(|p| Circle::new((p.cost, p.ret), 6, color.filled())))
                .map_err(|e| err(e.to_string()))?
                .label(algo.to_string())
                .legend(move |(x, y)| Circle::new((x + 8, y), 6, color.filled()));
        }
        // Labels sit just right of and above their markers (pixel offsets).
        chart
            .draw_series(finite.iter().map(|p| EmptyElement::at((p.cost, p.ret)) + Text::new(label(p), (9, -14), text)))
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_series_labels()
            // Reward–cost points gather top left (safe, good) and top right (good, unsafe).
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.5))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(svg)
}
