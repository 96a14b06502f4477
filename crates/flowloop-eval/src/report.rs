//! Text and JSON reports of an [`Evaluation`].
//!
//! JSON keys: APE and RPE give `rmse mean median std min max sse pairs` (evo's statistics plus the
//! number of pairs) at the top level; KITTI drift gives `t_rel_percent r_rel_deg_per_100m
//! segments` and `per_length`; the TartanAir metric gives `ate ate_scale scale rpe_trans
//! rpe_rot_rad rpe_pairs kitti_t_rel kitti_r_rel_deg_per_m`. Every report also carries `metric`,
//! `alignment`, `alignment_scale`, `reference` and `estimate`.

use super::metrics::{DeltaUnit, RpeRelation};
use super::{Alignment, Evaluation, Metric, MetricResult};
use serde_json::{Value, json};
use std::fmt::Write;

fn unit_of(eval: &Evaluation) -> &'static str {
    match eval.config.metric {
        Metric::Rpe => match eval.config.rpe.relation {
            RpeRelation::Translation | RpeRelation::PointDistance => "m",
            RpeRelation::AngleDeg => "deg",
            RpeRelation::AngleRad => "rad",
        },
        _ => "m",
    }
}

fn title(eval: &Evaluation) -> String {
    let cfg = &eval.config;
    let align = match cfg.alignment {
        Alignment::None => "not aligned",
        Alignment::Origin => "with origin alignment",
        Alignment::Se3 => "with SE(3) Umeyama alignment",
        Alignment::Sim3 => "with Sim(3) Umeyama alignment",
        Alignment::Scale => "scale corrected",
    };
    match cfg.metric {
        Metric::Ape => format!("APE w.r.t. translation part (m)\n({align})"),
        Metric::Rpe => {
            let rel = match cfg.rpe.relation {
                RpeRelation::Translation => "translation part (m)",
                RpeRelation::AngleDeg => "rotation angle in degrees (deg)",
                RpeRelation::AngleRad => "rotation angle in radians (rad)",
                RpeRelation::PointDistance => "point distance (m)",
            };
            let unit = match cfg.rpe.unit {
                DeltaUnit::Frames => "frames",
                DeltaUnit::Meters => "m",
            };
            let pairs = if cfg.rpe.all_pairs {
                "all pairs"
            } else {
                "consecutive pairs"
            };
            let from = if cfg.rpe.pairs_from_reference {
                "reference"
            } else {
                "estimate"
            };
            format!(
                "RPE w.r.t. {rel}\nfor delta = {} ({unit}) using {pairs} along the {from}\n({align})",
                cfg.rpe.delta
            )
        }
        Metric::Kitti => format!(
            "KITTI segment drift, lengths {:?} m, every {} frames\n({align})",
            cfg.kitti_lengths, cfg.kitti_step
        ),
        Metric::TartanAir => format!(
            "TartanAir evaluator ({} segments{})",
            if cfg.tartan.kittitype {
                "100-800 m"
            } else {
                "5-40 m"
            },
            if cfg.alignment.corrects_scale() {
                ", scale corrected"
            } else {
                ""
            }
        ),
    }
}

fn path_str(p: Option<&std::path::Path>) -> Value {
    p.map_or(Value::Null, |p| Value::String(p.display().to_string()))
}

/// The report as a text table (evo's layout for APE and RPE).
pub fn text(eval: &Evaluation) -> String {
    let mut out = title(eval);
    out.push('\n');
    let _ = writeln!(
        out,
        "reference: {}\nestimate:  {}",
        eval.reference
            .source()
            .map_or("(memory)".into(), |p| p.display().to_string()),
        eval.estimate
            .source()
            .map_or("(memory)".into(), |p| p.display().to_string()),
    );
    if eval.config.alignment.corrects_scale() && eval.config.metric != Metric::TartanAir {
        let _ = writeln!(out, "scale correction: {}", eval.alignment.scale);
    }
    out.push('\n');
    match &eval.result {
        MetricResult::Errors(e) => {
            let s = &e.stats;
            let unit = unit_of(eval);
            for (k, v) in [
                ("max", s.max),
                ("mean", s.mean),
                ("median", s.median),
                ("min", s.min),
                ("rmse", s.rmse),
                ("sse", s.sse),
                ("std", s.std),
            ] {
                let _ = writeln!(out, "{k:>10}  {v:.6} {unit}");
            }
            let _ = writeln!(out, "{:>10}  {}", "pairs", s.pairs);
        }
        MetricResult::Drift(d) => {
            let _ = writeln!(
                out,
                "{:>8}  {:>8}  {:>12}  {:>16}",
                "length", "segments", "t_rel (%)", "r_rel (deg/100m)"
            );
            for l in &d.per_length {
                let _ = writeln!(
                    out,
                    "{:>8.0}  {:>8}  {:>12.6}  {:>16.6}",
                    l.length, l.segments, l.t_rel_percent, l.r_rel_deg_per_100m
                );
            }
            let _ = writeln!(
                out,
                "{:>8}  {:>8}  {:>12.6}  {:>16.6}",
                "all", d.segments, d.t_rel_percent, d.r_rel_deg_per_100m
            );
        }
        MetricResult::Tartan(t) => {
            let opt = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{v:.6}"));
            let _ = writeln!(out, "{:>24}  {:.6} m", "ATE", t.ate);
            let _ = writeln!(out, "{:>24}  {:.6}", "ATE scale", t.ate_scale);
            let _ = writeln!(out, "{:>24}  {:.6}", "per-step scale", t.scale);
            let _ = writeln!(
                out,
                "{:>24}  {:.6} m ({} pairs)",
                "RPE translation (mean)", t.rpe_trans, t.rpe_pairs
            );
            let _ = writeln!(
                out,
                "{:>24}  {:.6} rad",
                "RPE rotation (mean)", t.rpe_rot_rad
            );
            let _ = writeln!(
                out,
                "{:>24}  {} m/m",
                "drift translation",
                opt(t.kitti_t_rel)
            );
            let _ = writeln!(
                out,
                "{:>24}  {} deg/m",
                "drift rotation",
                opt(t.kitti_r_rel_deg_per_m)
            );
        }
    }
    out
}

/// The report as JSON (keys in the [module docs](self)).
pub fn json(eval: &Evaluation) -> Value {
    let mut v = json!({
        "metric": eval.config.metric.name(),
        "alignment": eval.config.alignment.name(),
        "alignment_scale": eval.alignment.scale,
        "reference": path_str(eval.reference.source()),
        "estimate": path_str(eval.estimate.source()),
    });
    let extra = match &eval.result {
        MetricResult::Errors(e) => {
            let s = &e.stats;
            let mut m = json!({
                "unit": unit_of(eval),
                "rmse": s.rmse, "mean": s.mean, "median": s.median, "std": s.std,
                "min": s.min, "max": s.max, "sse": s.sse, "pairs": s.pairs,
            });
            if eval.config.metric == Metric::Rpe {
                m["rpe"] = serde_json::to_value(eval.config.rpe).unwrap_or(Value::Null);
            }
            m
        }
        MetricResult::Drift(d) => json!({
            "t_rel_percent": d.t_rel_percent,
            "r_rel_deg_per_100m": d.r_rel_deg_per_100m,
            "segments": d.segments,
            "per_length": serde_json::to_value(&d.per_length).unwrap_or(Value::Null),
        }),
        MetricResult::Tartan(t) => json!({
            "ate": t.ate, "ate_scale": t.ate_scale, "scale": t.scale,
            "rpe_trans": t.rpe_trans, "rpe_rot_rad": t.rpe_rot_rad, "rpe_pairs": t.rpe_pairs,
            "kitti_t_rel": t.kitti_t_rel, "kitti_r_rel_deg_per_m": t.kitti_r_rel_deg_per_m,
        }),
    };
    if let (Value::Object(base), Value::Object(more)) = (&mut v, extra) {
        base.extend(more);
    }
    v
}
