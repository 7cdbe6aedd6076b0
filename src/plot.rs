//! What both `fieldpilot sim` and the flight logs (`fieldpilot report`) draw: SVG charts with
//! plotters. The simulator's own top view (scenario, obstacles, P* rings) stays in
//! [`crate::sim::report`]; the flight log's in [`crate::flightlog`].

use crate::geometry::Vec3;
use std::path::Path;

/// A chart of f64 axes on an SVG, as every plot here draws one.
type Chart<'a, 'b> = plotters::prelude::ChartContext<
    'a,
    plotters::prelude::SVGBackend<'b>,
    plotters::prelude::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// The series' legend in its box, and the file written: how every plot here ends.
pub(crate) fn legend_and_present<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    root: &plotters::prelude::DrawingArea<
        plotters::prelude::SVGBackend<'b>,
        plotters::coord::Shift,
    >,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Per-axis error (north, east, down) against time: `sim`'s `error.svg`, and `report`'s for a
/// flight log (position minus goal).
pub fn error_series(path: &Path, title: &str, errs: &[(f64, Vec3)]) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let t0 = errs.first().map_or(0.0, |e| e.0);
    let t1 = errs.last().map_or(t0 + 1.0, |e| e.0.max(t0 + 1.0));
    let m = errs
        .iter()
        .map(|(_, e)| e.x.abs().max(e.y.abs()).max(e.z.abs()))
        .fold(0.1, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(t0..t1, (-1.05 * m)..(1.05 * m))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("error (m)")
        .draw()?;
    for (a, (name, colour)) in [("north", RED), ("east", BLUE), ("down", GREEN)]
        .into_iter()
        .enumerate()
    {
        chart
            .draw_series(LineSeries::new(
                errs.iter().map(|(t, e)| (*t, e[a])),
                colour.stroke_width(2),
            ))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    legend_and_present(&mut chart, &root)
}

/// A velocity loop's measured response against its identified model's, with the setpoints:
/// `fieldpilot identify`'s plot (one per axis group).
pub fn response(
    path: &Path,
    title: &str,
    measured: &[(f64, f64, f64)],
    modelled: &[(f64, f64)],
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let t0 = measured.first().map_or(0.0, |e| e.0);
    let t1 = measured.last().map_or(t0 + 1.0, |e| e.0.max(t0 + 1.0));
    let m = measured
        .iter()
        .map(|s| s.1.abs().max(s.2.abs()))
        .chain(modelled.iter().map(|s| s.1.abs()))
        .fold(0.1, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(t0..t1, (-1.05 * m)..(1.05 * m))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("velocity (m/s)")
        .draw()?;
    type Line<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);
    let lines: [Line; 3] = [
        (
            "setpoint",
            RGBColor(150, 150, 150),
            measured.iter().map(|s| (s.0, s.1)).collect(),
        ),
        (
            "measured",
            BLUE,
            measured.iter().map(|s| (s.0, s.2)).collect(),
        ),
        ("model", RED, modelled.to_vec()),
    ];
    for (name, colour, pts) in lines {
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    legend_and_present(&mut chart, &root)
}

/// Paths seen from above, north up (each series as (east, north) points, m): `fieldpilot
/// replay --plant`'s recorded and simulated flights with their goals.
pub fn paths(path: &Path, title: &str, series: &[(&str, Vec<(f64, f64)>)]) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let pts = || series.iter().flat_map(|s| s.1.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in pts() {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // Square, with a margin: a metre is as long either way.
    let half = 0.5 * (x1 - x0).max(y1 - y0).max(0.5) + 0.25;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .draw()?;
    for (k, (name, pts)) in series.iter().enumerate() {
        let colour = [BLACK, RED, RGBColor(120, 120, 255), GREEN][k % 4];
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(2)))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    legend_and_present(&mut chart, &root)
}
