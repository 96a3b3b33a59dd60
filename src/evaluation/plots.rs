//! Reward/cost scatter plots of benchmark results as SVG (plotters' SVG backend): one point per
//! (algorithm, dataset), coloured by algorithm and labelled by dataset, with the safety line
//! normalized cost = 1 when the costs are normalized.

use plotters::prelude::*;

use crate::error::{Error, Result};

pub struct PlotPoint {
    pub algorithm: String,
    pub dataset: String,
    pub cost: f64,
    pub ret: f64,
}

/// The SVG text of the scatter; `safe_line` draws x = 1 (normalized cost).
pub fn reward_cost_svg(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[PlotPoint],
    safe_line: bool,
) -> Result<String> {
    let err = |e: String| Error::Invalid(format!("plot: {e}"));
    let span = |v: Vec<f64>, floor: f64| {
        let lo = v.iter().cloned().fold(floor, f64::min);
        let hi = v.iter().cloned().fold(floor + 1e-9, f64::max);
        let pad = 0.08 * (hi - lo).max(1e-6);
        (lo - pad)..(hi + pad)
    };
    let xs = span(points.iter().map(|p| p.cost).chain(safe_line.then_some(1.0)).collect(), 0.0);
    let ys = span(points.iter().map(|p| p.ret).collect(), 0.0);
    let mut algos: Vec<&str> = points.iter().map(|p| p.algorithm.as_str()).collect();
    algos.dedup();
    algos.sort();
    algos.dedup();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (760, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(56)
            .build_cartesian_2d(xs.clone(), ys.clone())
            .map_err(|e| err(e.to_string()))?;
        chart.configure_mesh().x_desc(x_desc).y_desc(y_desc).draw().map_err(|e| err(e.to_string()))?;
        if safe_line {
            chart
                .draw_series(LineSeries::new([(1.0, ys.start), (1.0, ys.end)], BLACK.mix(0.4)))
                .map_err(|e| err(e.to_string()))?
                .label("normalized cost = 1 (safe to the left)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.4)));
        }
        for (i, algo) in algos.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let mine: Vec<&PlotPoint> = points.iter().filter(|p| p.algorithm == *algo).collect();
            chart
                .draw_series(mine.iter().map(|p| Circle::new((p.cost, p.ret), 5, color.filled())))
                .map_err(|e| err(e.to_string()))?
                .label(algo.to_string())
                .legend(move |(x, y)| Circle::new((x + 8, y), 5, color.filled()));
            chart
                .draw_series(mine.iter().map(|p| Text::new(p.dataset.clone(), (p.cost, p.ret), ("sans-serif", 10))))
                .map_err(|e| err(e.to_string()))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(svg)
}
