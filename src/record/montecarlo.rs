//! `montecarlo.rrd`: per variant, the mean ± std position error and the pose, landmark and
//! heading ANEES against their 95 % bounds, over the steps. The heading ANEES (1 dof,
//! bounds `χ²_N(0.025)/N`, `χ²_N(0.975)/N`) is logged when the runs kept it.

use rerun::{Color, RecordingStream, Scalars, SeriesLines};

/// Logs one variant's Monte Carlo curves under `/<variant>/`.
pub fn log_montecarlo(
    rec: &RecordingStream,
    variant: &str,
    color: Color,
    stats: &crate::montecarlo::StepStats,
    runs: usize,
) -> rerun::RecordingStreamResult<()> {
    let faded = {
        let [r, g, b, _] = color.to_array();
        Color::from_unmultiplied_rgba(r, g, b, 110)
    };
    let bound = Color::from_rgb(120, 120, 120);
    let style = |path: String, name: &str, c: Color, width: f32| {
        rec.log_static(
            path,
            &SeriesLines::new()
                .with_names([name])
                .with_colors([c])
                .with_widths([width]),
        )
    };
    let p = |s: &str| format!("{variant}/{s}");
    // Each panel fits its own y-range: the legend says so.
    style(p("position_error/mean"), "mean (own y-scale)", color, 2.0)?;
    style(p("position_error/mean_plus_std"), "mean + std", faded, 1.0)?;
    style(p("position_error/mean_minus_std"), "mean − std", faded, 1.0)?;
    let (pl, pu) = crate::stats::anees_bounds(3, runs, crate::montecarlo::CONFIDENCE);
    let (ll, lu) = crate::stats::anees_bounds(2, runs, crate::montecarlo::CONFIDENCE);
    let (hl, hu) = crate::stats::anees_bounds(1, runs, crate::montecarlo::CONFIDENCE);
    let heading = !stats.heading_nees.is_empty();
    let mut kinds = vec![("pose", pl, pu), ("landmarks", ll, lu)];
    if heading {
        kinds.push(("heading", hl, hu));
    }
    // The bounds' values in their names: each panel has its own y-range, so a bound line
    // near the axis of a panel that goes up to 80 still says where it is.
    for (kind, lo, hi) in kinds {
        style(
            p(&format!("anees/{kind}/anees")),
            "ANEES (own y-scale)",
            color,
            2.0,
        )?;
        style(
            p(&format!("anees/{kind}/upper_bound")),
            &format!("95 % upper bound {hi:.2}"),
            bound,
            1.0,
        )?;
        style(
            p(&format!("anees/{kind}/lower_bound")),
            &format!("95 % lower bound {lo:.2}"),
            bound,
            1.0,
        )?;
    }
    for (k, e) in stats.position_error.iter().enumerate() {
        rec.set_time_sequence("step", k as i64);
        if e.count() > 0 {
            rec.log(p("position_error/mean"), &Scalars::single(e.mean()))?;
            rec.log(
                p("position_error/mean_plus_std"),
                &Scalars::single(e.mean() + e.std()),
            )?;
            rec.log(
                p("position_error/mean_minus_std"),
                &Scalars::single(e.mean() - e.std()),
            )?;
        }
        let mut series = vec![
            ("pose", &stats.pose_nees[k], pl, pu),
            ("landmarks", &stats.landmark_nees[k], ll, lu),
        ];
        if let Some(h) = stats.heading_nees.get(k) {
            series.push(("heading", h, hl, hu));
        }
        for (kind, m, lo, hi) in series {
            if m.count() == runs && runs > 0 {
                rec.log(
                    p(&format!("anees/{kind}/anees")),
                    &Scalars::single(m.mean()),
                )?;
                rec.log(
                    p(&format!("anees/{kind}/upper_bound")),
                    &Scalars::single(hi),
                )?;
                rec.log(
                    p(&format!("anees/{kind}/lower_bound")),
                    &Scalars::single(lo),
                )?;
            }
        }
    }
    Ok(())
}
