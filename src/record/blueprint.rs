//! Blueprints: the layout a recording opens with.

use super::sweep::{path, plots, SweptKey, XAxis, HEADLINE};
use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    Blueprint, BlueprintPanel, ContainerLike, Grid, Horizontal, SelectionPanel, Spatial2DView,
    Tabs, TextDocumentView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};

/// The entity of the resolved configuration, a markdown document (see
/// [`super::log_properties`]).
pub const CONFIG_ENTITY: &str = "/config";

/// The entity of the run's summary table, a markdown document (see
/// [`super::log_summary_table`]).
pub const SUMMARY_ENTITY: &str = "/summary";

/// The summary and the configuration, as tabs.
fn documents() -> [ContainerLike; 2] {
    [
        TextDocumentView::new("summary")
            .with_origin(SUMMARY_ENTITY)
            .into(),
        TextDocumentView::new("configuration")
            .with_origin(CONFIG_ENTITY)
            .into(),
    ]
}

/// The side panels start collapsed and the time panel shows only its bar (play, scrub the
/// `step` timeline), leaving the views the room; the viewer's buttons open them.
fn collapsed(blueprint: Blueprint) -> Blueprint {
    blueprint
        .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed))
        .with_time_panel(
            TimePanel::new()
                .with_timeline("step")
                .with_state(PanelState::Collapsed),
        )
}

/// Blueprint of a single-variant recording: the map, the curves and the log; with
/// `observability`, a plot of the information along the unobservable directions too.
pub fn variant_blueprint(observability: bool) -> Blueprint {
    let map = Spatial2DView::new("map: truth grey (thin), estimate coloured, window orange")
        .with_origin("/")
        .with_contents(["+ /world/**"]);
    // Metres and radians on axes of their own.
    let position =
        TimeSeriesView::new("position error [m]").with_contents(["+ /metrics/error/position"]);
    let heading =
        TimeSeriesView::new("heading error [rad]").with_contents(["+ /metrics/error/heading"]);
    let residual = TimeSeriesView::new("whitened residual norm")
        .with_contents(["+ /metrics/residual/before", "+ /metrics/residual/after"]);
    let chi2 = TimeSeriesView::new("χ² by factor").with_contents([
        "+ /metrics/residual/observation",
        "+ /metrics/residual/prior",
        "+ /metrics/cost",
    ]);
    let time = TimeSeriesView::new("time [ms]").with_origin("/metrics/time");
    let [summary, configuration] = documents();
    let log: ContainerLike = Tabs::new([
        TextLogView::new("log").with_origin("/log").into(),
        summary,
        configuration,
    ])
    .into();
    let mut views: Vec<ContainerLike> = vec![
        position.into(),
        heading.into(),
        residual.into(),
        chi2.into(),
    ];
    if observability {
        views.push(
            TimeSeriesView::new("information along unobservable directions / λ_max")
                .with_origin("/metrics/observability")
                .into(),
        );
    }
    views.extend([time.into(), log]);
    let side: ContainerLike = Vertical::new(views).into();
    collapsed(Blueprint::new(
        Horizontal::new([map.into(), side]).with_column_shares(vec![3.0, 2.0]),
    ))
    .with_auto_views(false)
    .with_auto_layout(false)
}

/// Blueprint of a comparison: the variants' maps side by side above overlaid curves.
pub fn comparison_blueprint(variants: &[String]) -> Blueprint {
    let mut maps: Vec<ContainerLike> = variants
        .iter()
        .map(|v| {
            Spatial2DView::new(format!("{v}: truth grey, estimate in the variant's colour"))
                .with_origin(format!("/{v}"))
                // Not the true landmarks: the view then zooms on what the variant
                // estimated (its window, its ellipses) instead of the whole world. Each
                // variant's own recording shows them.
                .with_contents(["+ $origin/world/**", "- $origin/world/truth/landmarks"])
                .into()
        })
        .collect();
    let overlay = |title: &str, path: &str| -> ContainerLike {
        TimeSeriesView::new(title)
            .with_contents(variants.iter().map(|v| format!("+ /{v}/{path}")))
            .into()
    };
    let columns = if variants.len() <= 4 {
        variants.len()
    } else {
        variants.len().div_ceil(2)
    };
    // The summary and configuration fill the grid's free cell if it has one, else sit
    // beside the curves.
    let documents_in_grid = !variants.len().is_multiple_of(columns.max(1));
    if documents_in_grid {
        maps.push(Tabs::new(documents()).into());
    }
    let maps: ContainerLike = Grid::new(maps)
        .with_grid_columns(columns.max(1) as u32)
        .into();
    let mut curves: Vec<ContainerLike> = vec![
        overlay("position error [m]", "metrics/error/position"),
        overlay("heading error [rad]", "metrics/error/heading"),
        // Not the residual norms: each variant's is of its own problem (the batch's whole
        // graph, a window's few poses), so overlaying them compares nothing.
        overlay("step time [ms]", "metrics/time/step_ms"),
    ];
    if !documents_in_grid {
        curves.push(Tabs::new(documents()).into());
    }
    let curves: ContainerLike = Horizontal::new(curves).into();
    collapsed(Blueprint::new(
        Vertical::new([maps, curves]).with_row_shares(vec![3.0, 1.2]),
    ))
    .with_auto_views(false)
    .with_auto_layout(false)
}

/// Blueprint of `montecarlo.rrd`: per variant, side by side, the mean ± std position error
/// and the pose and landmark ANEES against their 95 % bounds.
pub fn montecarlo_blueprint(variants: &[String]) -> Blueprint {
    let all = vec![true; variants.len()];
    montecarlo_blueprint_with(variants, &all)
}

/// [`montecarlo_blueprint`], with a landmark ANEES panel only for the variants whose
/// `landmarks` flag is set (the front-end alone has no landmark covariance, so its panel
/// would stay empty). Each panel fits its own y-range (the Rust SDK sets no time series
/// view's axis range), which the curves' legend says; the bound lines' gives their values.
pub fn montecarlo_blueprint_with(variants: &[String], landmarks: &[bool]) -> Blueprint {
    let columns: Vec<ContainerLike> = variants
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let err = TimeSeriesView::new(format!("{v}: position error [m]"))
                .with_origin(format!("/{v}/position_error"));
            let pose = TimeSeriesView::new(format!("{v}: pose ANEES"))
                .with_origin(format!("/{v}/anees/pose"));
            let heading = TimeSeriesView::new(format!("{v}: heading ANEES"))
                .with_origin(format!("/{v}/anees/heading"));
            let mut views: Vec<ContainerLike> = vec![err.into(), pose.into(), heading.into()];
            if landmarks.get(i).copied().unwrap_or(true) {
                views.push(
                    TimeSeriesView::new(format!("{v}: landmark ANEES"))
                        .with_origin(format!("/{v}/anees/landmarks"))
                        .into(),
                );
            }
            Vertical::new(views).into()
        })
        .collect();
    collapsed(Blueprint::new(Horizontal::new(columns)))
        .with_auto_views(false)
        .with_auto_layout(false)
}

/// Blueprint of `sweep.rrd`: for each swept key, a tab with the headline plots against it
/// (online and final position RMSE, pose and landmark ANEES) and a tab with the other
/// metrics. A key's plots fill when its timeline is the one selected (the first key's is,
/// at first); the selection panel starts collapsed to leave the plots the room.
pub fn sweep_blueprint(keys: &[SweptKey<'_>], metrics: &[String]) -> Blueprint {
    let plots = plots(metrics.iter().cloned());
    let (headline, others): (Vec<&String>, Vec<&String>) =
        plots.iter().partition(|p| HEADLINE.contains(&p.as_str()));
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for k in keys {
        let axis = XAxis::of(k.key, k.values);
        let views = |names: &[&String]| -> Vec<ContainerLike> {
            names
                .iter()
                .map(|m| {
                    TimeSeriesView::new(format!("{m} vs {}", axis.timeline))
                        .with_origin(path(&[k.key, m]))
                        .into()
                })
                .collect()
        };
        tabs.push(
            Grid::new(views(&headline))
                .with_grid_columns(2)
                .with_name(format!("vs {}", axis.timeline))
                .into(),
        );
        if !others.is_empty() {
            tabs.push(
                Grid::new(views(&others))
                    .with_grid_columns(3)
                    .with_name(format!("vs {}: other metrics", axis.timeline))
                    .into(),
            );
        }
    }
    let first = keys
        .first()
        .map(|k| XAxis::of(k.key, k.values).timeline)
        .unwrap_or_default();
    // Collapsed: the bar that picks the timeline (the key plotted against) stays.
    Blueprint::new(Tabs::new(tabs))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed))
        .with_time_panel(
            TimePanel::new()
                .with_timeline(first)
                .with_state(PanelState::Collapsed),
        )
}
