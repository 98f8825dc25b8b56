//! Trend plots of runs (SVG via `plotters`): thin film PV/SP, thick sheet PV/SP and drum speed,
//! one colour per controller.

use super::Row;
use plotters::prelude::*;
use std::path::Path;

const COLOURS: [RGBColor; 3] = [RGBColor(0x1f, 0x77, 0xb4), RGBColor(0xd6, 0x27, 0x28), RGBColor(0x2c, 0xa0, 0x2c)];

/// Draws three stacked panels for every `(label, rows)` series into an SVG file.
pub fn draw(path: &Path, title: &str, series: &[(&str, &[Row])]) -> Result<(), String> {
    let root = SVGBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| e.to_string())?;
    let panels = root.split_evenly((3, 1));
    let t_max = series.iter().flat_map(|(_, r)| r.last()).map(|r| r.t_s / 3600.0).fold(0.0, f64::max).max(1e-3);
    type Get = fn(&Row) -> f64;
    let specs: [(&str, Get, Option<Get>); 3] = [
        ("thin film µm (true, SP dashed)", |r| r.thin_true_um, Some(|r| r.thin_sp_um)),
        ("thick sheet µm (true, SP dashed)", |r| r.thick_true_um, Some(|r| r.thick_sp_um)),
        ("drum speed m/min", |r| r.speed_actual_m_per_min, None),
    ];
    for (panel, (name, pv, sp)) in panels.iter().zip(specs) {
        let values =
            series.iter().flat_map(|(_, rows)| rows.iter().map(pv).chain(rows.iter().filter_map(|r| sp.map(|f| f(r)))));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let (lo, hi) = match (lo.is_finite() && hi.is_finite(), hi > lo) {
            (true, true) => (lo, hi),
            // A constant series (a drum held at one speed): a narrow band around its value, not
            // a 0 … 1 axis it is drawn off.
            (true, false) => {
                let d = (1e-3 * lo.abs()).max(1e-6);
                (lo - d, hi + d)
            }
            (false, _) => (0.0, 1.0),
        };
        let pad = 0.05 * (hi - lo);
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .caption(name, ("sans-serif", 16))
            .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc("time h").draw().map_err(|e| e.to_string())?;
        for (k, (label, rows)) in series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            chart
                .draw_series(LineSeries::new(rows.iter().map(|r| (r.t_s / 3600.0, pv(r))), colour.stroke_width(1)))
                .map_err(|e| e.to_string())?
                .label(*label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
            if let Some(sp) = sp {
                chart
                    .draw_series(DashedLineSeries::new(
                        rows.iter().map(|r| (r.t_s / 3600.0, sp(r))),
                        4,
                        4,
                        colour.mix(0.6).stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::modes::Mode;
    use crate::runner::Phase;

    /// Constant series are drawn on an axis around their value (before: 0 … 1, off the chart).
    #[test]
    fn a_constant_series_gets_an_axis_around_its_value() {
        let row = |k: usize| Row {
            t_s: 15.0 * k as f64,
            phase: Phase::Run,
            outer_mode: Mode::Man,
            inner_mode: Mode::Man,
            thin_pv_um: Some(85.0),
            outer_pv_um: None,
            thin_true_um: 85.0,
            thin_sp_um: 85.0,
            outer_out_um: Some(1040.0),
            thick_pv_um: Some(1040.0),
            thick_true_um: 1040.0,
            thick_sp_um: 1040.0,
            speed_cmd_m_per_min: 30.0,
            speed_actual_m_per_min: 30.0,
            drive_ready: true,
            inner_gain: None,
            outer_gain: None,
        };
        let rows: Vec<Row> = (0..20).map(row).collect();
        let path = std::env::temp_dir().join(format!("filmline-plot-{}.svg", std::process::id()));
        draw(&path, "flat", &[("CGPC", &rows)]).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        let labels: Vec<&str> = svg
            .split("<text")
            .skip(1)
            .filter_map(|t| t.split_once('>').and_then(|(_, rest)| rest.split_once("</text>")).map(|(l, _)| l.trim()))
            .collect();
        for value in ["85.0", "1040.0", "30.0"] {
            assert!(labels.contains(&value), "no {value} tick label in {labels:?}");
        }
    }
}
