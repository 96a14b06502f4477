//! `flowloop vpr-eval`: recall@1/5/10 of place recognizers on two aligned image folders.

use anyhow::{Context, Result, bail};
use flowloop::place_recognition::{
    DUPLICATE_GRAY_LEVELS, Describer, FusedDescriber, RawDescriptor, RecallReport,
    distinguishable_queries, evaluate_recall_on, load_images,
};
use std::path::PathBuf;

/// Arguments of `flowloop vpr-eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Database images (file order = place order).
    #[arg(long)]
    database: PathBuf,
    /// Query images; query `i` shows the place of database image `i`.
    #[arg(long)]
    queries: PathBuf,
    /// A match within this many files of the query's index counts as correct.
    #[arg(long, default_value_t = 1)]
    tolerance: usize,
    /// Models, comma-separated: `student`, `student-NAME` (an ablation's weights), `teacher`
    /// (every teacher), `teacherN`, `raw`, `triple` (the triple head's descriptor on the shared
    /// flow backbone, shipped `tiny` weights), or a fusion of them joined by `+`, each with an
    /// optional weight after `:` (default 1), e.g. `student:0.4+raw:0.6` (the cosine is the
    /// weighted sum of the parts' cosines).
    #[arg(long, default_value = "student")]
    model: String,
    /// Folder with `student.safetensors` and `teachers.safetensors` (default: the shipped
    /// weights).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Raw baseline thumbnail size `WxH`.
    #[arg(long, default_value = "64x32")]
    raw_size: String,
    /// Evaluate only files `START..END` of both folders (0-based, `END` exclusive and optional),
    /// e.g. `250..` to leave out pairs a model was fine-tuned on.
    #[arg(long)]
    range: Option<String>,
    /// Print JSON (keys `recall_at_1 recall_at_5 recall_at_10`, `distinguishable_recall` (@1, @5,
    /// @10) and `distinguishable_queries`; a list when several models).
    #[arg(long)]
    json: bool,
}

/// Parses `START..END` or `START..` into a half-open range.
pub fn parse_range(text: &str) -> Result<std::ops::Range<usize>> {
    let (a, b) = text
        .split_once("..")
        .with_context(|| format!("--range '{text}' must be START..END or START.."))?;
    let start = a
        .trim()
        .parse()
        .with_context(|| format!("--range '{text}': start"))?;
    let end = if b.trim().is_empty() {
        usize::MAX
    } else {
        b.trim()
            .parse()
            .with_context(|| format!("--range '{text}': end"))?
    };
    if end <= start {
        bail!("--range '{text}' is empty");
    }
    Ok(start..end)
}

fn raw(size: &str) -> Result<RawDescriptor> {
    let (w, h) = size
        .split_once('x')
        .context("--raw-size must be WxH, e.g. 64x32")?;
    Ok(RawDescriptor {
        width: w.parse().context("--raw-size width")?,
        height: h.parse().context("--raw-size height")?,
    })
}

#[cfg(feature = "learned")]
fn learned(name: &str, weights: &Option<PathBuf>) -> Result<Vec<Box<dyn Describer>>> {
    use flowloop::place_recognition::learned::{
        LearnedDescriber, default_weights_dir, load_networks,
    };
    let dir = weights.clone().unwrap_or_else(default_weights_dir);
    let student_file = format!("{name}.safetensors");
    let (file, wanted): (&str, Option<&str>) = match name {
        s if s == "student" || s.starts_with("student-") => {
            (student_file.as_str(), Some("student"))
        }
        "triple" => {
            return Ok(vec![Box::new(
                flowloop::place_recognition::learned::TripleHeadDescriber::shipped()?,
            )]);
        }
        "teacher" => ("teachers.safetensors", None),
        t if t.starts_with("teacher") => ("teachers.safetensors", Some(t)),
        other => {
            bail!("unknown model '{other}' (student, student-NAME, teacher, teacherN, triple, raw)")
        }
    };
    let path = dir.join(file);
    let (_, nets) = load_networks(&path)?;
    let mut out: Vec<Box<dyn Describer>> = Vec::new();
    for (prefix, net) in nets {
        if wanted.is_some_and(|w| w != prefix) {
            continue;
        }
        let label = if prefix == "student" {
            name.to_string()
        } else {
            prefix
        };
        out.push(Box::new(LearnedDescriber::new(net, label)));
    }
    if out.is_empty() {
        bail!("{}: no network named '{name}'", path.display());
    }
    Ok(out)
}

#[cfg(not(feature = "learned"))]
fn learned(name: &str, _weights: &Option<PathBuf>) -> Result<Vec<Box<dyn Describer>>> {
    bail!("model '{name}' needs the `learned` feature")
}

/// The describers one model name stands for (`teacher`: every teacher).
fn describers(name: &str, args: &Args) -> Result<Vec<Box<dyn Describer>>> {
    if name == "raw" {
        Ok(vec![Box::new(raw(&args.raw_size)?)])
    } else {
        learned(name, &args.weights)
    }
}

/// A fusion `A[:W]+B[:W]+...`.
fn fused(spec: &str, args: &Args) -> Result<FusedDescriber> {
    let mut parts = Vec::new();
    for part in spec.split('+').map(str::trim) {
        let (name, weight) = match part.split_once(':') {
            Some((n, w)) => (
                n.trim(),
                w.trim()
                    .parse::<f32>()
                    .with_context(|| format!("--model {spec}: weight of '{n}'"))?,
            ),
            None => (part, 1.0),
        };
        let mut found = describers(name, args)?;
        if found.len() != 1 {
            bail!(
                "--model {spec}: '{name}' is {} models, a fusion part must be one",
                found.len()
            );
        }
        parts.extend(found.drain(..).map(|d| (d, weight)));
    }
    Ok(FusedDescriber::new(parts)?)
}

/// Runs `flowloop vpr-eval`.
pub fn run(args: Args) -> Result<()> {
    let mut models: Vec<Box<dyn Describer>> = Vec::new();
    for m in args
        .model
        .split(',')
        .map(str::trim)
        .filter(|m| !m.is_empty())
    {
        if m.contains('+') {
            models.push(Box::new(fused(m, &args)?));
        } else {
            models.extend(describers(m, &args)?);
        }
    }
    if models.is_empty() {
        bail!("no model given");
    }
    let mut db = load_images(&args.database)?;
    let mut q = load_images(&args.queries)?;
    if let Some(text) = &args.range {
        let r = parse_range(text)?;
        let cut = |v: &mut Vec<_>, dir: &std::path::Path| -> Result<()> {
            if r.start >= v.len() {
                bail!(
                    "--range {text}: {} has only {} images",
                    dir.display(),
                    v.len()
                );
            }
            let end = r.end.min(v.len());
            v.truncate(end);
            v.drain(..r.start);
            Ok(())
        };
        cut(&mut db, &args.database)?;
        cut(&mut q, &args.queries)?;
    }
    let keep = distinguishable_queries(&db, args.tolerance, DUPLICATE_GRAY_LEVELS);
    let mut reports: Vec<RecallReport> = Vec::new();
    for m in &models {
        reports.push(evaluate_recall_on(
            m.as_ref(),
            &db,
            &q,
            args.tolerance,
            &keep,
        )?);
    }
    if args.json {
        let text = if reports.len() == 1 {
            serde_json::to_string_pretty(&reports[0])?
        } else {
            serde_json::to_string_pretty(&reports)?
        };
        println!("{text}");
    } else {
        println!(
            "database {} ({} images), queries {} ({} images), tolerance +-{}{}",
            args.database.display(),
            db.len(),
            args.queries.display(),
            q.len(),
            args.tolerance,
            args.range
                .as_ref()
                .map_or(String::new(), |r| format!(", files {r}"))
        );
        let distinguishable = reports.first().map_or(0, |r| r.distinguishable_queries);
        println!(
            "all {} queries, and the {distinguishable} distinguishable ones (no near-duplicate of \
             the true place beyond the tolerance: a standing vehicle or a black frame repeats it)",
            q.len()
        );
        println!(
            "{:<10} {:>9} {:>9} {:>10} {:>9} {:>9} {:>10} {:>12}",
            "model",
            "recall@1",
            "recall@5",
            "recall@10",
            "dist. @1",
            "dist. @5",
            "dist. @10",
            "ms/image"
        );
        for r in &reports {
            let [d1, d5, d10] = r.distinguishable_recall.unwrap_or([f64::NAN; 3]);
            println!(
                "{:<10} {:>9.3} {:>9.3} {:>10.3} {d1:>9.3} {d5:>9.3} {d10:>10.3} {:>12.3}",
                r.model, r.recall_at_1, r.recall_at_5, r.recall_at_10, r.ms_per_image
            );
        }
    }
    Ok(())
}
