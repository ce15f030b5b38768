//! Ablation grids (thesis table 2.3): one training run per combination of the varied settings,
//! tabulated as markdown and CSV with the train and test losses.

use std::path::Path;

use depthgen_datasets::{Split, fsio};
use serde::Serialize;

use crate::data::{self, TrainData};
use crate::trainer::{self, Progress, TrainConfig, TrainError, TrainOptions};

/// One varied setting and its values, e.g. `history=1,2,4,8`.
#[derive(Debug, Clone, PartialEq)]
pub struct Vary {
    pub key: String,
    pub values: Vec<String>,
}

impl std::str::FromStr for Vary {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (key, values) = s
            .split_once('=')
            .ok_or_else(|| format!("--vary {s:?}: expected KEY=V1,V2,..."))?;
        let values: Vec<String> = values.split(',').map(|v| v.trim().to_string()).collect();
        if values.iter().any(String::is_empty) {
            return Err(format!("--vary {s:?}: empty value"));
        }
        let cfg = TrainConfig::default();
        for v in &values {
            apply(&mut cfg.clone(), key, v)?;
        }
        Ok(Self {
            key: key.to_string(),
            values,
        })
    }
}

/// Sets `key` to `value` in `cfg`.
pub fn apply(cfg: &mut TrainConfig, key: &str, value: &str) -> Result<(), String> {
    let bad = |what: &str| format!("--vary {key}={value}: expected {what}");
    match key {
        "history" => cfg.history = value.parse().map_err(|_| bad("an integer"))?,
        "stride" => cfg.stride = value.parse().map_err(|_| bad("an integer"))?,
        "spacing" => {
            cfg.history_spacing_s = Some(value.parse().map_err(|_| bad("seconds"))?);
        }
        "bins" => cfg.bins = value.parse().map_err(|_| bad("an integer"))?,
        "lr" => cfg.lr = value.parse().map_err(|_| bad("a number"))?,
        "decoder" => cfg.decoder = value.parse()?,
        "loss" => cfg.loss = value.parse()?,
        "batch" => cfg.batch = value.parse().map_err(|_| bad("an integer"))?,
        "epochs" => cfg.epochs = value.parse().map_err(|_| bad("an integer"))?,
        _ => {
            return Err(format!(
                "--vary {key}: unknown setting (history, stride, spacing, bins, lr, decoder, loss, batch, epochs)"
            ));
        }
    }
    Ok(())
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct AblationRow {
    pub name: String,
    pub decoder: String,
    pub history: usize,
    /// Frames between the history's frames, or the seconds between them ("0.2 s").
    pub stride: String,
    pub bins: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub test_loss: f64,
    pub test_mae_m: f64,
    pub parameters: usize,
}

/// Refuses a grid that would silently merge or repeat runs: a setting varied twice, or a value
/// listed twice for one setting.
pub fn check_grid(vary: &[Vary]) -> Result<(), String> {
    if vary.is_empty() {
        return Err("give at least one --vary KEY=V1,V2,...".into());
    }
    for (i, v) in vary.iter().enumerate() {
        if vary[..i].iter().any(|w| w.key == v.key) {
            return Err(format!(
                "--vary {}: given twice; list every value in one flag, e.g. --vary {}=1,2",
                v.key, v.key
            ));
        }
        for (j, value) in v.values.iter().enumerate() {
            if v.values[..j].contains(value) {
                return Err(format!("--vary {}: value {value} listed twice", v.key));
            }
        }
    }
    Ok(())
}

/// Every combination of the varied values over `base`.
pub fn combinations(base: &TrainConfig, vary: &[Vary]) -> Vec<(String, TrainConfig)> {
    let mut out = vec![(String::new(), base.clone())];
    for v in vary {
        let mut next = Vec::new();
        for (name, cfg) in &out {
            for value in &v.values {
                let mut c = cfg.clone();
                apply(&mut c, &v.key, value).expect("validated when parsed");
                let n = if name.is_empty() {
                    format!("{}={value}", v.key)
                } else {
                    format!("{name},{}={value}", v.key)
                };
                next.push((n, c));
            }
        }
        out = next;
    }
    out
}

/// Runs (or resumes) every combination under `out/<name>/` and writes `out/ablation.md` and
/// `out/ablation.csv`.
pub fn ablate(
    base: &TrainConfig,
    vary: &[Vary],
    data_dir: &Path,
    data: &TrainData,
    out: &Path,
    progress: &mut dyn FnMut(&str, Progress),
) -> Result<Vec<AblationRow>, TrainError> {
    check_grid(vary).map_err(TrainError::Config)?;
    let mut rows = Vec::new();
    let test_split = if data::has_split(data, Split::Test) {
        Split::Test
    } else {
        Split::Val
    };
    for (name, cfg) in combinations(base, vary) {
        let dir = out.join(name.replace([',', '='], "_"));
        let report = trainer::train(
            &cfg,
            data_dir,
            data,
            &dir,
            &TrainOptions {
                resume: true,
                ..TrainOptions::default()
            },
            &mut |p| progress(&name, p),
        )?;
        let (rc, model) = trainer::load_run(&dir, &burn::tensor::Device::flex())?;
        let (_, ev) = trainer::evaluate(&rc, &model, data, test_split)?;
        rows.push(AblationRow {
            name: name.clone(),
            decoder: cfg.decoder.to_string(),
            history: cfg.history,
            stride: match cfg.history_spacing_s {
                Some(spacing) => format!("{spacing} s"),
                None => cfg.stride.to_string(),
            },
            bins: cfg.bins,
            lr: cfg.lr,
            train_loss: report.history.last().map_or(f64::NAN, |h| h.train_loss),
            test_loss: ev.loss,
            test_mae_m: ev.metrics.mae_m,
            parameters: report.parameters,
        });
    }
    write_tables(out, &rows)?;
    Ok(rows)
}

fn write_tables(out: &Path, rows: &[AblationRow]) -> Result<(), TrainError> {
    let mut md = String::from(
        "| Model | History | Time stride | # bins | Learning rate | Train loss | Test loss | Test MAE (m) | Parameters |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut csv =
        String::from("model,history,stride,bins,lr,train_loss,test_loss,test_mae_m,parameters\n");
    let best = rows
        .iter()
        .map(|r| r.test_loss)
        .fold(f64::INFINITY, f64::min);
    for r in rows {
        let cells = [
            r.decoder.clone(),
            r.history.to_string(),
            r.stride.clone(),
            r.bins.to_string(),
            format!("{}", r.lr),
            format!("{:.4}", r.train_loss),
            format!("{:.4}", r.test_loss),
            format!("{:.4}", r.test_mae_m),
            r.parameters.to_string(),
        ];
        let line = if r.test_loss == best {
            cells
                .iter()
                .map(|c| format!("**{c}**"))
                .collect::<Vec<_>>()
                .join(" | ")
        } else {
            cells.join(" | ")
        };
        md.push_str(&format!("| {line} |\n"));
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{}\n",
            r.decoder,
            r.history,
            r.stride,
            r.bins,
            r.lr,
            r.train_loss,
            r.test_loss,
            r.test_mae_m,
            r.parameters
        ));
    }
    fsio::write_atomic(&out.join("ablation.md"), md.as_bytes())?;
    fsio::write_atomic(&out.join("ablation.csv"), csv.as_bytes())?;
    Ok(())
}
