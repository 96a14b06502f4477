//! The report of an experiment as `flowloop continual` prints and plots it: text tables of top-1
//! accuracy by strategy and sample count, by stage, per session and the teachers' query cost,
//! with paper C's expected order checked; and the two panels of its plot (top-1 against the
//! transfer cost N, and top-1 by stage).

use crate::experiment::{ExperimentResult, StrategyResult};
use crate::sessions::SessionSet;
use flowloop::eval::plot::{PALETTE, Panel, Series};
use std::fmt::Write as _;

/// Paper C's reported order, best first (section 5.2, figures 5 and 6).
const PAPER_ORDER: [&str; 5] = ["replay", "mixup", "entropy", "rr", "us"];

fn ordered(result: &ExperimentResult) -> Vec<&str> {
    let mut names: Vec<&str> = ["replay", "mixup", "entropy", "rr", "prior", "us"]
        .into_iter()
        .filter(|n| result.strategies.contains_key(*n))
        .collect();
    for k in result.strategies.keys() {
        if !names.contains(&k.as_str()) {
            names.push(k);
        }
    }
    names
}

/// A strategy x N table: a header row of `N=..`, then one row per strategy whose cells are
/// `cell(strategy, n)`, right-aligned in `width` columns.
fn strategy_table(
    s: &mut String,
    r: &ExperimentResult,
    names: &[&str],
    ns: &[usize],
    width: usize,
    cell: impl Fn(&StrategyResult, usize) -> String,
) {
    let _ = write!(s, "{:<9}", "strategy");
    for n in ns {
        let _ = write!(s, "{:>width$}", format!("N={n}"));
    }
    let _ = writeln!(s);
    for name in names {
        let st = &r.strategies[*name];
        let _ = write!(s, "{name:<9}");
        for &n in ns {
            let _ = write!(s, "{:>width$}", cell(st, n));
        }
        let _ = writeln!(s);
    }
}

/// The text tables of `r` (the experiment run on `sessions`), as `flowloop continual` prints
/// them.
pub fn tables(r: &ExperimentResult, sessions: &SessionSet) -> String {
    let mut s = String::new();
    let ns: Vec<usize> = {
        let mut v = r.config.samples.clone();
        v.sort_unstable();
        v.dedup();
        v
    };
    let names = ordered(r);
    let _ = writeln!(
        s,
        "\nsessions: {} training ({}), test `{}` ({}), embedding `{}` ({})",
        sessions.train.len(),
        {
            let mut c: Vec<&str> = sessions
                .train
                .iter()
                .map(|t| t.condition.as_str())
                .collect();
            c.dedup();
            c.join(" -> ")
        },
        sessions.test.name,
        sessions.test.condition,
        sessions.embedding.name,
        sessions.embedding.condition
    );
    let _ = writeln!(
        s,
        "{} scenarios x {} teachers, K = {} classes per robot, |C| = {}, {} test frames",
        r.config.scenarios, r.config.teachers, r.config.classes, r.num_classes, r.test_frames
    );

    let _ = writeln!(
        s,
        "\nTop-1 after the last stage vs knowledge-transfer cost N (pseudo samples per class), mean ± sd over scenarios"
    );
    strategy_table(&mut s, r, &names, &ns, 15, |st, n| {
        let m = st.top1_by_samples.get(&n).copied().unwrap_or(f64::NAN);
        let sd = st.top1_std.get(&n).copied().unwrap_or(f64::NAN);
        format!("{m:.3} ± {sd:.3}")
    });
    let rf = &r.reference;
    let _ = writeln!(
        s,
        "References: student alone (stage 0) {:.3}; joint training on all {} robots' data {:.3}; ceiling (test frames in classes some robot knows) {:.3}",
        rf.student_top1,
        r.config.teachers + 1,
        rf.joint_top1,
        rf.known_fraction
    );
    let _ = writeln!(
        s,
        "\nSamples sent by the {} teachers together (mean per scenario)",
        r.config.teachers
    );
    strategy_table(&mut s, r, &names, &ns, 10, |st, n| {
        format!(
            "{:.1}",
            st.transfer_cost.get(&n).copied().unwrap_or(f64::NAN)
        )
    });

    let _ = writeln!(
        s,
        "\nTop-1 after each stage (0 = student alone, i = after teacher i)"
    );
    for n in &ns {
        let _ = writeln!(s, "  N = {n}");
        for name in &names {
            let st = &r.strategies[*name];
            if let Some(v) = st.top1_by_stage.get(n) {
                let line: Vec<String> = v.iter().map(|a| format!("{a:.3}")).collect();
                let _ = writeln!(s, "    {name:<9}{}", line.join("  "));
            }
        }
    }

    let _ = writeln!(
        s,
        "\nForgetting on the student's original classes: top-1 on them at stage 0 minus after the last stage"
    );
    strategy_table(&mut s, r, &names, &ns, 10, |st, n| {
        format!("{:.3}", st.forgetting.get(&n).copied().unwrap_or(f64::NAN))
    });

    let _ = writeln!(
        s,
        "\nOrder by top-1 at each N (paper C: replay >= mixup >= entropy >= rr > us)"
    );
    for n in &ns {
        let mut v: Vec<(&str, f64)> = names
            .iter()
            .map(|k| {
                (
                    *k,
                    r.strategies[*k]
                        .top1_by_samples
                        .get(n)
                        .copied()
                        .unwrap_or(f64::NAN),
                )
            })
            .collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1));
        let order: Vec<String> = v.iter().map(|(k, a)| format!("{k} {a:.3}")).collect();
        let pairs: Vec<String> = PAPER_ORDER
            .windows(2)
            .filter_map(|w| {
                let a = r.strategies.get(w[0])?.top1_by_samples.get(n)?;
                let b = r.strategies.get(w[1])?.top1_by_samples.get(n)?;
                let holds = if w[1] == "us" { a > b } else { a >= b };
                Some(format!(
                    "{}{}{}: {}",
                    w[0],
                    if w[1] == "us" { ">" } else { ">=" },
                    w[1],
                    if holds { "yes" } else { "no" }
                ))
            })
            .collect();
        let _ = writeln!(s, "  N={n:<3} {}", order.join(" > "));
        if !pairs.is_empty() {
            let _ = writeln!(s, "         {}", pairs.join(", "));
        }
    }

    let t = &r.timing;
    let _ = writeln!(
        s,
        "\nTimings: {} supervised trainings {:.2} s each, {} distillations {:.2} s each; {:.1} µs per teacher query; total {:.1} s",
        t.supervised_trainings,
        t.supervised_train_s,
        t.distill_trainings,
        t.distill_train_s,
        t.us_per_query,
        t.total_s
    );
    let per: Vec<String> = t
        .ms_per_pseudo_sample
        .iter()
        .map(|(k, v)| format!("{k} {v:.3}"))
        .collect();
    let _ = writeln!(s, "ms per pseudo sample from a teacher: {}", per.join(", "));
    s
}

/// The two panels of the experiment's plot: top-1 after the last stage against the samples per
/// class `N` (log axis), and top-1 by stage at `N = stage_n` (default: the largest `N`).
pub fn plot_panels(r: &ExperimentResult, stage_n: Option<usize>) -> [Panel; 2] {
    let names = ordered(r);
    let mut ns = r.config.samples.clone();
    ns.sort_unstable();
    ns.dedup();
    let color = |k: &str| match k {
        "replay" => PALETTE[3],
        "mixup" => PALETTE[4],
        "entropy" => PALETTE[2],
        "rr" => PALETTE[0],
        "prior" => PALETTE[5],
        "us" => PALETTE[7],
        _ => PALETTE[1],
    };
    let mut series: Vec<Series> = names
        .iter()
        .map(|k| Series {
            label: (*k).to_string(),
            color: color(k),
            points: r.strategies[*k]
                .top1_by_samples
                .iter()
                .map(|(&n, &v)| (n as f64, v))
                .collect(),
        })
        .collect();
    if let (Some(&lo), Some(&hi)) = (ns.first(), ns.last()) {
        series.push(Series {
            label: "joint (all data)".into(),
            color: PALETTE[6],
            points: vec![
                (lo as f64, r.reference.joint_top1),
                (hi as f64, r.reference.joint_top1),
            ],
        });
    }
    let a = Panel {
        title: "top-1 vs transfer cost".into(),
        x_label: "N per class".into(),
        y_label: "top-1 after last stage".into(),
        log_x: true,
        x_ticks: ns.iter().map(|&n| n as f64).collect(),
        series,
    };
    let n_stage = stage_n.unwrap_or_else(|| ns.last().copied().unwrap_or(1));
    let b = Panel {
        title: format!("top-1 by stage, N={n_stage}"),
        x_label: "stage".into(),
        y_label: "top-1".into(),
        log_x: false,
        x_ticks: (0..=r.config.teachers).map(|t| t as f64).collect(),
        series: names
            .iter()
            .filter_map(|k| {
                let v = r.strategies[*k].top1_by_stage.get(&n_stage)?;
                Some(Series {
                    label: (*k).to_string(),
                    color: color(k),
                    points: v.iter().enumerate().map(|(i, &a)| (i as f64, a)).collect(),
                })
            })
            .collect(),
    };
    [a, b]
}
