//! A bundle as perception on the CPU: frames in, the 4 x 7 grid out, through the bundle's own
//! ONNX files in tract, with the ring of the last H encoder outputs (the first frame repeated
//! until the ring is full, every `stride`-th frame). The same algorithm as the bundle's
//! `perception.py` on the Jetson; `depthgen bundle run` prints its grids to check that script.

use std::path::Path;

use candle_core::Device;
use depthgen_train::data::HistoryRing;
use depthgen_train::perception::scratch_input;
use depthgen_train::preprocess::preprocess;

use crate::ExportError;
use crate::bundle::{BundleManifest, read_manifest};
use depthgen_deploy::collision::readout::GridReadout;

use crate::decoder::{GRID_OUTPUT, PROBABILITIES_OUTPUT};
use crate::run::OnnxModel;

/// Loaded graphs and the ring.
#[derive(Debug)]
pub struct BundlePerception {
    manifest: BundleManifest,
    encoder: Option<OnnxModel>,
    decoder: OnnxModel,
    ring: HistoryRing,
    readout: GridReadout,
}

impl BundlePerception {
    /// Loads the bundle in `dir` (its manifest and graphs; run `bundle verify` for the hashes).
    pub fn load(dir: &Path) -> Result<Self, ExportError> {
        let manifest = read_manifest(dir)?;
        // Each graph must be the file the manifest lists (its SHA-256): a bundle changed after
        // export does not fly.
        let read = |file: &str| {
            let path = dir.join(file);
            let error = |message: String| ExportError::File {
                path: path.display().to_string(),
                message,
            };
            let bytes = std::fs::read(&path).map_err(|e| error(e.to_string()))?;
            let listed = manifest
                .files
                .get(file)
                .ok_or_else(|| error("not listed in the bundle's manifest.json".into()))?;
            let sha = depthgen_datasets::fsio::sha256_hex(&bytes);
            if sha != listed.sha256 {
                return Err(error(format!(
                    "sha256 {sha}, the manifest says {} (file changed after export: `depthgen bundle verify` says more)",
                    listed.sha256
                )));
            }
            Ok(bytes)
        };
        let encoder = match &manifest.encoder {
            Some(e) => Some(OnnxModel::load(&read(&e.file)?, &e.file)?),
            None => None,
        };
        let decoder = OnnxModel::load(&read(&manifest.decoder.file)?, &manifest.decoder.file)?;
        let ring = HistoryRing::new(manifest.history, manifest.stride);
        Ok(Self {
            manifest,
            encoder,
            decoder,
            ring,
            readout: GridReadout::Expectation,
        })
    }

    /// How the grid is read off the decoder: its `grid` output (the expectation) or a quantile
    /// of its `probabilities` output over the manifest's bins.
    pub fn with_readout(mut self, readout: GridReadout) -> Self {
        self.readout = readout;
        self
    }

    /// Refuses a camera of `camera_hz` where the bundle's history stride was computed for another
    /// rate (a run trained with a spacing in seconds); frame-stride bundles take any rate.
    pub fn check_camera_rate(&self, camera_hz: f64) -> Result<(), ExportError> {
        match self.manifest.camera_hz {
            Some(rate) if (rate - camera_hz).abs() > 1e-6 * rate.max(1.0) => {
                Err(ExportError::Bundle {
                    path: "manifest.json".into(),
                    message: format!(
                        "camera_hz {rate}: its history stride is {} frames at that rate; this camera runs at {camera_hz} Hz (export the run again with --camera-hz {camera_hz})",
                        self.manifest.stride
                    ),
                })
            }
            _ => Ok(()),
        }
    }

    pub fn manifest(&self) -> &BundleManifest {
        &self.manifest
    }

    /// One frame's entry of the ring: its features, or the scratch baseline's normalised frame.
    fn ring_entry(&self, rgb: &[u8], width: usize, height: usize) -> Result<Vec<f32>, ExportError> {
        let m = &self.manifest;
        let (Some(encoder), Some(info)) = (&self.encoder, &m.encoder) else {
            let (ih, iw) = m.preprocessing.input_hw;
            return Ok(scratch_input(rgb, (height, width), (ih / 8, iw / 8)));
        };
        let shape = info
            .inputs
            .first()
            .map(|b| b.shape.clone())
            .unwrap_or_default();
        let input: Vec<f32> = if shape.len() == 4 && shape[3] == 3 {
            // Camera input: float32 pixels, NHWC, at the camera size.
            if (shape[1], shape[2]) != (height, width) {
                return Err(ExportError::Shape(format!(
                    "frame is {width}x{height}, encoder.onnx takes {}x{}",
                    shape[2], shape[1]
                )));
            }
            rgb.iter().map(|&v| f32::from(v)).collect()
        } else {
            let (ih, iw) = m.preprocessing.input_hw;
            preprocess(rgb, (height, width), (ih, iw), &Device::Cpu)
                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                .map_err(|e| ExportError::Shape(e.to_string()))?
        };
        let out = encoder.run(&[(&shape, &input)])?;
        Ok(out.into_iter().next().map(|(_, v)| v).unwrap_or_default())
    }

    /// Adds an RGB frame (row-major, interleaved) and returns the grid (m, row-major).
    pub fn grid(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Vec<f32>, ExportError> {
        if rgb.len() != width * height * 3 {
            return Err(ExportError::Shape(format!(
                "frame of {} bytes, expected {width} x {height} x 3",
                rgb.len()
            )));
        }
        let entry = self.ring_entry(rgb, width, height)?;
        let x = self.ring.push(entry);
        let info = &self.manifest.decoder;
        let shape = info
            .inputs
            .first()
            .map(|b| b.shape.clone())
            .unwrap_or_default();
        let outputs = self.decoder.run(&[(&shape, &x)])?;
        let output = |name: &str| {
            info.outputs
                .iter()
                .position(|b| b.name == name)
                .and_then(|i| outputs.get(i))
                .map(|(_, v)| v)
                .ok_or_else(|| ExportError::Tract(format!("decoder.onnx has no {name} output")))
        };
        match self.readout {
            GridReadout::Expectation => Ok(output(GRID_OUTPUT)?.clone()),
            GridReadout::Quantile(_) => {
                let probabilities = output(PROBABILITIES_OUTPUT)?;
                let cells = output(GRID_OUTPUT)?.len();
                let mut grid = vec![0.0f32; cells];
                self.readout
                    .read(probabilities, &self.manifest.bins_m, &mut grid);
                Ok(grid)
            }
        }
    }
}
