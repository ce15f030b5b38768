//! A trained run as the closed loop's perception (`depthgen fly --perception run:DIR`): frames
//! in, the 4 x 7 grid out, with a ring of the last frames so each frame is prepared once.
//! Scratch-baseline runs read RGB directly; cached-encoder runs fly as an exported bundle
//! (`depthgen_export::perception::BundlePerception`), which holds the encoder graph.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};

use crate::data::{HistoryRing, MEAN, STD, resize_area_chw};
use burn::tensor::activation::softmax;
use depthgen_deploy::collision::readout::GridReadout;

use crate::model::{DepthModel, EncoderKind, SCRATCH_STRIDE, bins_tensor};
use crate::trainer::{RunConfig, TrainError, load_run};

/// A loaded run and its frame ring.
#[derive(Debug)]
pub struct RunPerception {
    run: RunConfig,
    model: DepthModel,
    bins: Tensor<1>,
    device: Device,
    /// Frames between the history's entries at the camera's rate.
    stride: usize,
    /// Prepared frames for the history window.
    ring: HistoryRing,
    readout: GridReadout,
}

impl RunPerception {
    /// Loads `run_dir` (config.json + weights.safetensors) on the CPU for a camera of
    /// `camera_hz` frames a second (a run trained with a history spacing in seconds takes its
    /// stride from it).
    pub fn load(run_dir: &Path, camera_hz: f64) -> Result<Self, TrainError> {
        let device = Device::flex();
        let (run, model) = load_run(run_dir, &device)?;
        if run.shape.encoder != EncoderKind::Scratch {
            return Err(TrainError::Run {
                path: run_dir.to_path_buf(),
                message: "a cached-encoder run needs the Depth-Anything encoder in the loop: export it (`depthgen export --run DIR --encoder-weights W --encoder-input normalized --out B`: any camera size) and fly the bundle (`--perception run:B`)".into(),
            });
        }
        let bins = bins_tensor(&run.bins_m, &device);
        let stride = run
            .config
            .history_window()
            .stride_at(Some(camera_hz).filter(|r| r.is_finite() && *r > 0.0));
        let ring = HistoryRing::new(run.config.history, stride);
        Ok(Self {
            run,
            model,
            bins,
            device,
            stride,
            ring,
            readout: GridReadout::Expectation,
        })
    }

    /// How the grid is read off the bin softmax: the expectation (as trained) or a quantile.
    pub fn with_readout(mut self, readout: GridReadout) -> Self {
        self.readout = readout;
        self
    }

    /// The run's config.
    pub fn run_config(&self) -> &RunConfig {
        &self.run
    }

    /// Frames between the history's entries at this camera's rate.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Adds one RGB frame (row-major interleaved, `width` x `height`) and returns the grid (m,
    /// row-major) predicted from the last `history` frames at the run's stride (or spacing) (the first frame
    /// repeated until the ring is full).
    pub fn grid(&mut self, rgb: &[u8], width: u32, height: u32) -> Result<Vec<f32>, TrainError> {
        let (w, h) = (width as usize, height as usize);
        if rgb.len() != w * h * 3 {
            return Err(TrainError::Config(format!(
                "frame of {} bytes, expected {w} x {h} x 3",
                rgb.len()
            )));
        }
        let frame = scratch_input(rgb, (h, w), self.run.config.scratch_feature_hw);
        let history = self.run.config.history.max(1);
        let x = self.ring.push(frame);
        let (fh, fw) = self.run.config.scratch_feature_hw;
        let (oh, ow) = (fh * SCRATCH_STRIDE, fw * SCRATCH_STRIDE);
        let input =
            Tensor::<4>::from_data(TensorData::new(x, [1, history * 3, oh, ow]), &self.device);
        let read = |t: Tensor<4>| {
            t.into_data()
                .try_to_vec::<f32>()
                .map_err(|e| TrainError::Config(format!("reading the predicted grid: {e:?}")))
        };
        match self.readout {
            GridReadout::Expectation => {
                let grid = self.model.forward(input, &self.bins);
                read(grid.unsqueeze_dim(0))
            }
            GridReadout::Quantile(_) => {
                let logits = self.model.logits(input);
                let [_, k, rows, cols] = logits.dims();
                let probabilities = read(softmax(logits, 1))?;
                if k != self.run.bins_m.len() {
                    return Err(TrainError::Config(format!(
                        "the model predicts {k} bins, the run's config lists {}",
                        self.run.bins_m.len()
                    )));
                }
                let mut grid = vec![0.0f32; rows * cols];
                self.readout
                    .read(&probabilities, &self.run.bins_m, &mut grid);
                Ok(grid)
            }
        }
    }
}

/// One RGB frame (row-major interleaved, `h` x `w`) as the scratch baseline's input: area-resized
/// to 8 x `feature_hw`, planar (3, H, W), ImageNet-normalised, as training reads frames.
pub fn scratch_input(rgb: &[u8], (h, w): (usize, usize), feature_hw: (usize, usize)) -> Vec<f32> {
    let (oh, ow) = (feature_hw.0 * SCRATCH_STRIDE, feature_hw.1 * SCRATCH_STRIDE);
    let planar = resize_area_chw(rgb, (h, w), (oh, ow));
    let plane = oh * ow;
    planar
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let ch = i / plane;
            (f32::from(p) / 255.0 - MEAN[ch]) / STD[ch]
        })
        .collect()
}
