//! The deployment bundle a user copies to the Jetson: `manifest.json` (versions, hashes, shapes,
//! bindings, normalisation, camera, bins, corridor, NMPC config, opset and op list),
//! `encoder.onnx` (cached-encoder runs) and `decoder.onnx`, a test case (frame, the graphs' inputs
//! and outputs recorded from tract, the reference grid from burn/candle), `build_engines.sh` with
//! `check_engines.py`. Written into a temporary folder and renamed into place; verified by hashes
//! and by running the graphs on the test case again.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use depthgen_datasets::fsio;
use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::runtime::ControllerConfig;
use depthgen_deploy::runtime::client::CfmpcClient;
use depthgen_deploy::{CollisionModel, PinholeCamera};
use depthgen_train::model::{DepthModel, EncoderKind, bins_tensor};
use depthgen_train::perception::scratch_input;
use depthgen_train::preprocess::{IMAGENET_MEAN, IMAGENET_STD, preprocess};
use depthgen_train::trainer::{RunConfig, load_run, read_safetensors};
use depthgen_train::{Encoder, EncoderConfig};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::ExportError;
use crate::decoder::decoder_graph;
use crate::encoder::{EncoderInput, encoder_graph};
use crate::graph::{Binding, ExportedGraph, IR_VERSION, OPSET};
use crate::run::{OnnxModel, fma_count};
use crate::unsupported_ops;

/// Version of the bundle layout and manifest.
pub const BUNDLE_FORMAT: u32 = 1;
/// Largest difference between tract's grid and the reference implementation's (m).
pub const GRID_TOLERANCE_M: f32 = 1e-4;
/// Largest difference between tract's features and candle's (absolute).
pub const FEATURE_TOLERANCE: f32 = 1e-4;

/// What one ONNX file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphInfo {
    pub file: String,
    pub opset: i64,
    pub ir_version: i64,
    /// Every operator type the graph uses (all inside TensorRT 8.5's ONNX operator list).
    pub op_types: Vec<String>,
    pub inputs: Vec<Binding>,
    pub outputs: Vec<Binding>,
    /// Scalars in weight initializers (batch norm folded).
    pub parameters: usize,
    /// Multiply-accumulates per run (tract's cost model: convolutions and matrix products).
    pub fma: u64,
    /// Nodes the engine build keeps in FP32 (decomposed LayerNorms, NVIDIA/TensorRT#2564).
    pub fp32_layers: Vec<String>,
}

/// How frames become the graphs' inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preprocessing {
    /// The encoder's (or the scratch baseline's) input, h x w.
    pub input_hw: (usize, usize),
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// In words, what the caller does before the first graph.
    pub description: String,
}

/// The recorded test case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestCase {
    /// The camera frame (PNG).
    pub frame: String,
    /// The encoder graph's input for that frame (raw little-endian f32), when there is an encoder.
    pub encoder_input: Option<String>,
    /// The encoder's output from tract (raw little-endian f32).
    pub features: Option<String>,
    /// The decoder's input: the frame's features (or frames) repeated `history` times, as the
    /// ring holds them right after start (raw little-endian f32).
    pub decoder_input: String,
    /// The grid tract computes from `decoder_input` (m, row-major): what an engine must match.
    pub expected_grid: Vec<f32>,
    pub expected_probabilities: Vec<f32>,
    /// The grid of the reference implementation (candle encoder + burn decoder).
    pub reference_grid: Vec<f32>,
    /// max |tract - reference| over the grid (m) and over the features.
    pub grid_error_m: f32,
    pub feature_error: Option<f32>,
}

/// A file of the bundle.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    pub sha256: String,
    pub bytes: u64,
}

/// `manifest.json` of a bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleManifest {
    pub format_version: u32,
    pub versions: BTreeMap<String, String>,
    pub git_revision: String,
    /// Every other file of the bundle with its hash (paths relative to the bundle).
    pub files: BTreeMap<String, FileEntry>,
    pub encoder: Option<GraphInfo>,
    pub decoder: GraphInfo,
    /// The encoder settings the weights need (heads, version, position interpolation).
    pub encoder_config: Option<EncoderConfig>,
    pub encoder_weights_sha256: Option<String>,
    pub preprocessing: Preprocessing,
    pub camera: PinholeCamera,
    pub bins_m: Vec<f64>,
    pub grid: (usize, usize),
    pub history: usize,
    /// Frames between the ring's entries (the run's training stride, or its spacing in seconds
    /// at `camera_hz`).
    pub stride: usize,
    /// The camera rate the stride was computed for, Hz (runs trained with a spacing in seconds
    /// only: frames at another rate would span another time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_hz: Option<f64>,
    pub collision_model: CollisionModel,
    pub nmpc: NmpcConfig,
    pub run: RunConfig,
    pub test: TestCase,
    /// The engine build: script, precision and what stays FP32.
    pub engines: EngineBuild,
    /// The controller's config (`cfmpc.json`) and the cfmpc builds in the bundle.
    pub cfmpc: CfmpcInfo,
}

/// The deployment binary in the bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CfmpcInfo {
    pub config: String,
    /// (target triple, file).
    pub binaries: Vec<(String, String)>,
    /// `cfmpc-src.tar`: `tar xf cfmpc-src.tar && cd cfmpc-src &&
    /// cargo build --release --offline --locked`.
    pub source: Option<String>,
    pub protocol_version: u16,
}

/// How the TensorRT engines are (or were) built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EngineBuild {
    pub script: String,
    pub check: String,
    pub precision: String,
    pub tensorrt: String,
    pub note: String,
}

/// The encoder half of an export: weights file, its settings, loaded on the CPU.
#[derive(Debug)]
pub struct EncoderSource {
    pub weights: PathBuf,
    pub config: EncoderConfig,
    pub input: EncoderInputChoice,
}

/// Which encoder input the graph takes (see [`EncoderInput`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderInputChoice {
    /// f32 NHWC pixel values at the camera size; resize and normalisation in the graph.
    Camera,
    /// f32 NCHW at the encoder size, normalised by the caller.
    Normalized,
}

/// Everything an export needs.
#[derive(Debug)]
pub struct ExportRequest {
    pub run_dir: PathBuf,
    pub encoder: Option<EncoderSource>,
    /// The test frame: RGB bytes, width, height.
    pub frame: (Vec<u8>, u32, u32),
    pub camera: PinholeCamera,
    /// The camera's frame rate, Hz (sets the history stride of a run trained with a spacing in
    /// seconds).
    pub camera_hz: f64,
    pub collision_model: CollisionModel,
    pub nmpc: NmpcConfig,
    pub git_revision: String,
    /// cfmpc builds to include: (target triple, binary).
    pub cfmpc: Vec<(String, PathBuf)>,
    /// cfmpc's source with Cargo.lock and vendored crates, as a tar (`scripts/vendor_cfmpc.py`).
    pub cfmpc_source: Option<PathBuf>,
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct ExportReport {
    pub manifest: BundleManifest,
    pub dir: PathBuf,
}

impl ExportReport {
    /// What the export wrote, for the terminal: the graphs' sizes, the test case's agreement
    /// and the folder; one line each, newline-terminated.
    pub fn summary(&self) -> String {
        use std::fmt::Write as _;
        let m = &self.manifest;
        let mut s = String::new();
        if let Some(e) = &m.encoder {
            let _ = writeln!(
                s,
                "encoder.onnx: {} parameters, {:.2} GFMA, inputs {:?}, {} FP32 layers",
                e.parameters,
                e.fma as f64 / 1e9,
                e.inputs.iter().map(|b| &b.shape).collect::<Vec<_>>(),
                e.fp32_layers.len()
            );
        }
        let _ = writeln!(
            s,
            "decoder.onnx: {} parameters, {:.3} GFMA, input {:?}",
            m.decoder.parameters,
            m.decoder.fma as f64 / 1e9,
            m.decoder.inputs.first().map(|b| &b.shape)
        );
        let _ = writeln!(
            s,
            "test case: tract grid vs reference max error {:.2e} m{}",
            m.test.grid_error_m,
            m.test
                .feature_error
                .map(|e| format!(", features {e:.2e}"))
                .unwrap_or_default()
        );
        let _ = writeln!(s, "bundle written to {}", self.dir.display());
        s
    }
}

fn file_error(path: &Path, message: impl Into<String>) -> ExportError {
    ExportError::File {
        path: path.display().to_string(),
        message: message.into(),
    }
}

fn le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn from_le_bytes(path: &Path, bytes: &[u8], expected: usize) -> Result<Vec<f32>, ExportError> {
    if bytes.len() != expected.saturating_mul(4) {
        return Err(file_error(
            path,
            format!("{} bytes, expected {expected} float32 values", bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(
            0.0,
            |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
        )
}

fn graph_info(file: &str, g: &ExportedGraph) -> Result<GraphInfo, ExportError> {
    let bad = unsupported_ops(&g.op_types);
    if !bad.is_empty() {
        return Err(ExportError::Shape(format!(
            "{file} uses operators outside TensorRT 8.5's set: {bad:?}"
        )));
    }
    Ok(GraphInfo {
        file: file.into(),
        opset: OPSET,
        ir_version: IR_VERSION,
        op_types: g.op_types.iter().cloned().collect(),
        inputs: g.inputs.clone(),
        outputs: g.outputs.clone(),
        parameters: g.parameters,
        fma: fma_count(&g.bytes, file)?,
        fp32_layers: g.fp32_layers.clone(),
    })
}

/// The bundle's files in the order they are listed: (name, bytes).
type BundleFiles = Vec<(String, Vec<u8>)>;

/// The encoder's part of the bundle and the decoder's input for the test frame.
struct EncoderPart {
    info: Option<GraphInfo>,
    /// max |tract - candle| over the features, and candle's features as the ring holds them.
    test: Option<(f32, Vec<f32>)>,
    decoder_input: Vec<f32>,
    input_hw: (usize, usize),
    description: String,
    weights_sha256: Option<String>,
}

/// The decoder graph with its outputs on the test case and burn's reference grid.
struct DecoderPart {
    info: GraphInfo,
    expected_grid: Vec<f32>,
    expected_probabilities: Vec<f32>,
    reference_grid: Vec<f32>,
    grid_error_m: f32,
}

/// Builds both graphs, runs them in tract on the test frame, compares with the reference
/// implementations, and writes the bundle to `out` (which must not exist or be empty). The
/// steps: graphs (encoder, decoder), test case, scripts and cfmpc builds, manifest.
pub fn write_bundle(req: &ExportRequest, out: &Path) -> Result<ExportReport, ExportError> {
    let device = burn::tensor::Device::flex();
    let (run, model) =
        load_run(&req.run_dir, &device).map_err(|e| file_error(&req.run_dir, e.to_string()))?;
    let weights_path = req.run_dir.join("weights.safetensors");
    let (tensors, _) =
        read_safetensors(&weights_path).map_err(|e| file_error(&weights_path, e.to_string()))?;
    let frame_hw = check_test_frame(req)?;
    let mut files: BundleFiles = Vec::new();
    let encoder = match run.shape.encoder {
        EncoderKind::Cached => cached_encoder_part(req, &run, frame_hw, &mut files)?,
        EncoderKind::Scratch => scratch_encoder_part(&req.frame.0, &run, frame_hw),
    };
    let decoder = decoder_part((&run, &model, &device), &tensors, &encoder, &mut files)?;
    let test = test_case(
        &req.frame.0,
        frame_hw,
        &encoder,
        decoder.grids(),
        &mut files,
    )?;
    let cfmpc = deploy_files(req, encoder.info.as_ref(), &mut files)?;
    let manifest = bundle_manifest(req, &run, &files, encoder, decoder.info, test, cfmpc);
    write_files(out, &files, &manifest)?;
    Ok(ExportReport {
        manifest,
        dir: out.to_path_buf(),
    })
}

/// The test frame's size (height, width), which must be the camera's.
fn check_test_frame(req: &ExportRequest) -> Result<(usize, usize), ExportError> {
    let (rgb, width, height) = &req.frame;
    let (width, height) = (*width as usize, *height as usize);
    if rgb.len() != width * height * 3 || width == 0 || height == 0 {
        return Err(ExportError::Shape(format!(
            "test frame: {} bytes for {width}x{height} RGB",
            rgb.len()
        )));
    }
    if (req.camera.width as usize, req.camera.height as usize) != (width, height) {
        return Err(ExportError::Shape(format!(
            "test frame is {width}x{height}, the camera {}x{}",
            req.camera.width, req.camera.height
        )));
    }
    Ok((height, width))
}

fn weights_error(e: impl std::fmt::Display) -> ExportError {
    ExportError::Weights(e.to_string())
}

/// A Depth-Anything run: the encoder graph checked in tract against candle on the test frame.
fn cached_encoder_part(
    req: &ExportRequest,
    run: &RunConfig,
    (height, width): (usize, usize),
    files: &mut BundleFiles,
) -> Result<EncoderPart, ExportError> {
    let (shape, rgb, history) = (&run.shape, &req.frame.0, run.shape.history);
    let src = req.encoder.as_ref().ok_or_else(|| {
        ExportError::Weights(
            "this run decodes Depth-Anything features: give the encoder weights (--encoder-weights)".into(),
        )
    })?;
    let encoder = Encoder::load(&src.weights, src.config, &Device::Cpu)
        .map_err(|e| file_error(&src.weights, e.to_string()))?;
    if encoder.dim() != shape.feature_channels {
        return Err(file_error(
            &src.weights,
            format!(
                "encoder width {} but the run decodes {} channels",
                encoder.dim(),
                shape.feature_channels
            ),
        ));
    }
    let (fh, fw) = shape.feature_hw;
    let (ih, iw) = (fh * 14, fw * 14);
    let weights = encoder.export_weights().map_err(weights_error)?;
    let position = encoder
        .position_embedding_values(fh, fw)
        .map_err(weights_error)?;
    let input = match src.input {
        EncoderInputChoice::Camera => EncoderInput::Camera { height, width },
        EncoderInputChoice::Normalized => EncoderInput::Normalized,
    };
    let graph = encoder_graph(&weights, &position, (ih, iw), input)?;
    // Reference: candle on the preprocessed frame.
    let pre = preprocess(rgb, (height, width), (ih, iw), &Device::Cpu).map_err(weights_error)?;
    let reference = encoder.forward(&pre).map_err(weights_error)?;
    let reference: Vec<f32> = reference[3]
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(weights_error)?;
    let (input_shape, input_values) = encoder_test_input(input, rgb, &pre, (ih, iw))?;
    let onnx = OnnxModel::load(&graph.bytes, "encoder.onnx")?;
    let out = onnx.run(&[(&input_shape, &input_values)])?;
    let features = out.into_iter().next().map(|(_, v)| v).unwrap_or_default();
    let feature_error = max_abs_diff(&features, &reference);
    if feature_error.is_nan() || feature_error > FEATURE_TOLERANCE {
        return Err(ExportError::Tract(format!(
            "encoder.onnx differs from the candle encoder by {feature_error} (tolerance {FEATURE_TOLERANCE})"
        )));
    }
    let info = graph_info("encoder.onnx", &graph)?;
    let ring = |values: &[f32]| -> Vec<f32> {
        (0..history).flat_map(|_| values.iter().copied()).collect()
    };
    files.push(("encoder.onnx".into(), graph.bytes));
    files.push(("test/encoder_input.f32".into(), le_bytes(&input_values)));
    files.push(("test/features.f32".into(), le_bytes(&features)));
    let sha =
        fsio::sha256_file(&src.weights).map_err(|e| file_error(&src.weights, e.to_string()))?;
    Ok(EncoderPart {
        info: Some(info),
        test: Some((feature_error, ring(&reference))),
        decoder_input: ring(&features),
        input_hw: (ih, iw),
        description: encoder_description(input, (ih, iw), history),
        weights_sha256: Some(sha),
    })
}

/// The encoder graph's test input: the camera frame as float pixels (NHWC), or the frame
/// preprocessed by candle (NCHW); with its shape.
fn encoder_test_input(
    input: EncoderInput,
    rgb: &[u8],
    pre: &candle_core::Tensor,
    (ih, iw): (usize, usize),
) -> Result<(Vec<usize>, Vec<f32>), ExportError> {
    Ok(match input {
        EncoderInput::Camera { height, width } => (
            vec![1, height, width, 3],
            rgb.iter().map(|&v| f32::from(v)).collect(),
        ),
        EncoderInput::Normalized => (
            vec![1, 3, ih, iw],
            pre.flatten_all()
                .and_then(|t| t.to_vec1())
                .map_err(weights_error)?,
        ),
    })
}

/// How a user prepares the encoder's input, in words (the manifest's preprocessing).
fn encoder_description(input: EncoderInput, (ih, iw): (usize, usize), history: usize) -> String {
    match input {
        EncoderInput::Camera { height, width } => format!(
            "encoder.onnx takes the camera frame as float32 (1, {height}, {width}, 3) RGB values 0..255 and resizes (bicubic, A = -0.75, half-pixel) and normalises inside; decoder.onnx takes the last {history} feature maps, oldest first"
        ),
        EncoderInput::Normalized => format!(
            "resize the RGB frame to {ih}x{iw} (bicubic, A = -0.75, half-pixel, on values / 255), subtract mean and divide by std per channel, NCHW float32; decoder.onnx takes the last {history} feature maps, oldest first"
        ),
    }
}

/// A scratch-baseline run: no encoder graph; the decoder takes the resized frames.
fn scratch_encoder_part(rgb: &[u8], run: &RunConfig, frame_hw: (usize, usize)) -> EncoderPart {
    let (fh, fw) = run.shape.feature_hw;
    let history = run.shape.history;
    let frame = scratch_input(rgb, frame_hw, (fh, fw));
    let ring: Vec<f32> = (0..history).flat_map(|_| frame.iter().copied()).collect();
    let (ih, iw) = (fh * 8, fw * 8);
    EncoderPart {
        info: None,
        test: None,
        decoder_input: ring,
        input_hw: (ih, iw),
        description: format!(
            "scratch baseline: area-resize the RGB frame to {ih}x{iw}, values / 255, subtract mean and divide by std per channel, planar (3, {ih}, {iw}) float32; decoder.onnx takes the last {history} frames, oldest first"
        ),
        weights_sha256: None,
    }
}

/// The decoder graph run in tract against burn on the same input.
fn decoder_part(
    (run, model, device): (&RunConfig, &DepthModel, &burn::tensor::Device),
    tensors: &depthgen_train::trainer::NamedTensors,
    encoder: &EncoderPart,
    files: &mut BundleFiles,
) -> Result<DecoderPart, ExportError> {
    let (shape, history) = (&run.shape, run.shape.history);
    let (fh, fw) = shape.feature_hw;
    let graph = decoder_graph(run, tensors)?;
    let decoder_shape = graph
        .inputs
        .first()
        .map(|b| b.shape.clone())
        .unwrap_or_default();
    let onnx = OnnxModel::load(&graph.bytes, "decoder.onnx")?;
    let outputs = onnx.run(&[(&decoder_shape, &encoder.decoder_input)])?;
    let output = |name: &str| {
        graph
            .outputs
            .iter()
            .position(|b| b.name == name)
            .and_then(|i| outputs.get(i))
            .map(|(_, v)| v.clone())
            .ok_or_else(|| ExportError::Tract(format!("decoder.onnx has no output {name}")))
    };
    let expected_grid = output(crate::decoder::GRID_OUTPUT)?;
    let expected_probabilities = output(crate::decoder::PROBABILITIES_OUTPUT)?;
    let reference_input = match &encoder.test {
        Some((_, reference_ring)) => reference_ring.clone(),
        None => encoder.decoder_input.clone(),
    };
    let burn_shape = match shape.encoder {
        EncoderKind::Cached => [1, history * shape.feature_channels, fh, fw],
        EncoderKind::Scratch => [1, history * 3, fh * 8, fw * 8],
    };
    let x = burn::tensor::Tensor::<4>::from_data(
        burn::tensor::TensorData::new(reference_input, burn_shape),
        device,
    );
    let reference_grid: Vec<f32> = model
        .forward(x, &bins_tensor(&run.bins_m, device))
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| ExportError::Weights(format!("reading burn's grid: {e:?}")))?;
    let grid_error_m = max_abs_diff(&expected_grid, &reference_grid);
    // With an encoder, tract's features feed tract's decoder and candle's feed burn's: the
    // difference carries the encoder's too, still far under a millimetre.
    if grid_error_m.is_nan() || grid_error_m > GRID_TOLERANCE_M {
        return Err(ExportError::Tract(format!(
            "decoder.onnx grid differs from burn's by {grid_error_m} m (tolerance {GRID_TOLERANCE_M} m)"
        )));
    }
    let info = graph_info("decoder.onnx", &graph)?;
    files.push(("decoder.onnx".into(), graph.bytes));
    files.push((
        "test/decoder_input.f32".into(),
        le_bytes(&encoder.decoder_input),
    ));
    Ok(DecoderPart {
        info,
        expected_grid,
        expected_probabilities,
        reference_grid,
        grid_error_m,
    })
}

impl DecoderPart {
    /// The test case's grids: (expected, probabilities, reference, error).
    fn grids(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>, f32) {
        (
            self.expected_grid.clone(),
            self.expected_probabilities.clone(),
            self.reference_grid.clone(),
            self.grid_error_m,
        )
    }
}

/// The test frame as PNG and the test case that names the bundle's test files.
fn test_case(
    rgb: &[u8],
    (height, width): (usize, usize),
    encoder: &EncoderPart,
    (expected_grid, expected_probabilities, reference_grid, grid_error_m): (
        Vec<f32>,
        Vec<f32>,
        Vec<f32>,
        f32,
    ),
    files: &mut BundleFiles,
) -> Result<TestCase, ExportError> {
    let mut png = Vec::new();
    depthgen_datasets::image::encode_png_rgb(
        rgb,
        width as u32,
        height as u32,
        depthgen_datasets::image::PngLevel::Balanced,
        &mut png,
    )
    .map_err(|e| ExportError::Shape(format!("encoding the test frame: {e}")))?;
    files.push(("test/frame.png".into(), png));
    let with_encoder = |name: &str| encoder.info.as_ref().map(|_| name.to_string());
    Ok(TestCase {
        frame: "test/frame.png".into(),
        encoder_input: with_encoder("test/encoder_input.f32"),
        features: with_encoder("test/features.f32"),
        decoder_input: "test/decoder_input.f32".into(),
        expected_grid,
        expected_probabilities,
        reference_grid,
        grid_error_m,
        feature_error: encoder.test.as_ref().map(|(e, _)| *e),
    })
}

/// The engine scripts, `perception.py`, `cfmpc.json` and the cfmpc builds and source.
fn deploy_files(
    req: &ExportRequest,
    encoder: Option<&GraphInfo>,
    files: &mut BundleFiles,
) -> Result<CfmpcInfo, ExportError> {
    let script = build_engines_script(encoder);
    files.push(("build_engines.sh".into(), script.into_bytes()));
    files.push((
        "check_engines.py".into(),
        CHECK_ENGINES_PY.as_bytes().to_vec(),
    ));
    files.push(("perception.py".into(), PERCEPTION_PY.as_bytes().to_vec()));
    let controller = ControllerConfig {
        nmpc: req.nmpc.clone(),
        camera: req.camera,
        ..ControllerConfig::default()
    };
    let text = serde_json::to_string_pretty(&controller)
        .map_err(|e| ExportError::Shape(format!("cfmpc.json: {e}")))?;
    files.push(("cfmpc.json".into(), (text + "\n").into_bytes()));
    let mut binaries = Vec::new();
    for (target, path) in &req.cfmpc {
        let bytes = std::fs::read(path).map_err(|e| file_error(path, e.to_string()))?;
        let name = format!("cfmpc-{target}");
        binaries.push((target.clone(), name.clone()));
        files.push((name, bytes));
    }
    let source = match &req.cfmpc_source {
        None => None,
        Some(path) => {
            let bytes = std::fs::read(path).map_err(|e| file_error(path, e.to_string()))?;
            files.push(("cfmpc-src.tar".into(), bytes));
            Some("cfmpc-src.tar".to_string())
        }
    };
    Ok(CfmpcInfo {
        config: "cfmpc.json".into(),
        binaries,
        source,
        protocol_version: depthgen_deploy::runtime::protocol::VERSION,
    })
}

/// The manifest: every file hashed, the graphs, the run, the camera and controller settings.
fn bundle_manifest(
    req: &ExportRequest,
    run: &RunConfig,
    files: &BundleFiles,
    encoder: EncoderPart,
    decoder: GraphInfo,
    test: TestCase,
    cfmpc: CfmpcInfo,
) -> BundleManifest {
    let entry = |bytes: &Vec<u8>| FileEntry {
        sha256: fsio::hex(&Sha256::digest(bytes)),
        bytes: bytes.len() as u64,
    };
    BundleManifest {
        format_version: BUNDLE_FORMAT,
        versions: versions(),
        git_revision: req.git_revision.clone(),
        files: files
            .iter()
            .map(|(name, bytes)| (name.clone(), entry(bytes)))
            .collect(),
        encoder: encoder.info,
        decoder,
        encoder_config: req.encoder.as_ref().map(|e| e.config),
        encoder_weights_sha256: encoder.weights_sha256,
        preprocessing: Preprocessing {
            input_hw: encoder.input_hw,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            description: encoder.description,
        },
        camera: req.camera,
        bins_m: run.bins_m.clone(),
        grid: run.shape.grid,
        history: run.shape.history,
        stride: run.config.history_window().stride_at(Some(req.camera_hz)),
        camera_hz: run.config.history_spacing_s.map(|_| req.camera_hz),
        collision_model: req.collision_model,
        nmpc: req.nmpc.clone(),
        run: run.clone(),
        test,
        engines: engine_build(),
        cfmpc,
    }
}

/// How the engines are built on the target and checked against the test case.
fn engine_build() -> EngineBuild {
    EngineBuild {
        script: "build_engines.sh".into(),
        check: "check_engines.py".into(),
        precision: "FP16, with the decomposed LayerNorm layers (encoder.fp32_layers) kept in FP32: TensorRT's FP16 overflows in their reductions (NVIDIA/TensorRT#2564)".into(),
        tensorrt: "8.5 (JetPack 5.1); engines are tied to the device and TensorRT version, so they are built on the target".into(),
        note: "build_engines.sh runs trtexec, then check_engines.py runs each engine on the test case and compares with the recorded tract outputs".into(),
    }
}

/// Versions recorded in the manifest.
pub fn versions() -> BTreeMap<String, String> {
    let mut v = depthgen_train::trainer::versions();
    v.insert("tract-onnx".into(), "0.23.10".into());
    v.insert("candle".into(), "0.11.1".into());
    v.insert("onnx_opset".into(), OPSET.to_string());
    v
}

/// Writes every file into `out.partial`, then renames it to `out`: a bundle is whole or absent.
fn write_files(
    out: &Path,
    files: &[(String, Vec<u8>)],
    manifest: &BundleManifest,
) -> Result<(), ExportError> {
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map(|mut d| d.next().is_none())
            .unwrap_or(false);
        if !empty {
            return Err(file_error(
                out,
                "exists and is not empty: choose a new --out (a bundle is never overwritten)",
            ));
        }
        std::fs::remove_dir(out).map_err(|e| file_error(out, e.to_string()))?;
    }
    let mut partial = out.as_os_str().to_os_string();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| file_error(&partial, e.to_string()))?;
    }
    let result = (|| -> Result<(), ExportError> {
        std::fs::create_dir_all(partial.join("test"))
            .map_err(|e| file_error(&partial, e.to_string()))?;
        for (name, bytes) in files {
            let path = partial.join(name);
            std::fs::write(&path, bytes).map_err(|e| file_error(&path, e.to_string()))?;
        }
        set_executable(&partial.join("build_engines.sh"))?;
        for (name, _) in files {
            if name.starts_with("cfmpc-") {
                set_executable(&partial.join(name))?;
            }
        }
        let text = serde_json::to_string_pretty(manifest)
            .map_err(|e| ExportError::Shape(format!("manifest: {e}")))?;
        let path = partial.join("manifest.json");
        std::fs::write(&path, text + "\n").map_err(|e| file_error(&path, e.to_string()))?;
        std::fs::rename(&partial, out).map_err(|e| file_error(out, e.to_string()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    result
}

#[cfg(unix)]
fn set_executable(path: &Path) -> Result<(), ExportError> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755))
        .map_err(|e| file_error(path, e.to_string()))
}

#[cfg(not(unix))]
fn set_executable(_path: &Path) -> Result<(), ExportError> {
    Ok(())
}

/// `build_engines.sh`: trtexec FP16 engines, the encoder's LayerNorm layers pinned to FP32, the
/// workspace from `WORKSPACE_MIB`; then `check_engines.py` on the test case.
fn build_engines_script(encoder: Option<&GraphInfo>) -> String {
    let mut s = String::from(
        "#!/bin/sh\n\
         # Builds the TensorRT engines of this bundle on the target (Jetson Xavier NX, JetPack 5.1,\n\
         # TensorRT 8.5): engines are tied to the device and the TensorRT version.\n\
         # FP16, except the decomposed LayerNorm layers, which stay FP32 (their reductions overflow\n\
         # in FP16: NVIDIA/TensorRT#2564). Then checks each engine on the bundle's test case.\n\
         # Usage: ./build_engines.sh   (TRTEXEC=/path/to/trtexec WORKSPACE_MIB=2048 to override)\n\
         set -eu\n\
         cd \"$(dirname \"$0\")\"\n\
         TRTEXEC=${TRTEXEC:-}\n\
         if [ -z \"$TRTEXEC\" ]; then\n\
         \x20 if command -v trtexec >/dev/null 2>&1; then TRTEXEC=trtexec;\n\
         \x20 elif [ -x /usr/src/tensorrt/bin/trtexec ]; then TRTEXEC=/usr/src/tensorrt/bin/trtexec;\n\
         \x20 else echo \"build_engines.sh: trtexec not found (JetPack installs it in /usr/src/tensorrt/bin)\" >&2; exit 1; fi\n\
         fi\n\
         WORKSPACE_MIB=${WORKSPACE_MIB:-2048}\n",
    );
    if let Some(enc) = encoder {
        let layers: Vec<String> = enc
            .fp32_layers
            .iter()
            .map(|n| format!("{n}:fp32"))
            .collect();
        s.push_str(&format!(
            "\"$TRTEXEC\" --onnx=encoder.onnx --saveEngine=encoder.engine --fp16 \\\n  --precisionConstraints=obey \\\n  --layerPrecisions={} \\\n  --memPoolSize=workspace:\"$WORKSPACE_MIB\"\n",
            layers.join(",")
        ));
    }
    s.push_str(
        "\"$TRTEXEC\" --onnx=decoder.onnx --saveEngine=decoder.engine --fp16 \\\n  --memPoolSize=workspace:\"$WORKSPACE_MIB\"\n\
         python3 check_engines.py --trtexec \"$TRTEXEC\"\n",
    );
    s
}

/// Runs each engine on the recorded test inputs through trtexec (`--loadInputs`,
/// `--exportOutput`) and compares with the recorded tract outputs; standard library only.
const CHECK_ENGINES_PY: &str = include_str!("check_engines.py");

/// The perception side on the Jetson: frames -> engines (or onnxruntime) -> ring -> grid ->
/// GRID messages to cfmpc; the algorithm of [`crate::perception::BundlePerception`].
const PERCEPTION_PY: &str = include_str!("perception.py");

/// What `bundle verify` found.
#[derive(Debug, Clone)]
pub struct VerifyReport {
    pub files: usize,
    pub grid_error_m: f32,
    pub feature_error: Option<f32>,
    /// Per cfmpc build: target and what its probe said (or why it was not run).
    pub cfmpc: Vec<(String, String)>,
}

/// The launcher a cfmpc build for `target` needs here: none for the host's architecture,
/// `qemu-aarch64` (user mode, when on PATH) for aarch64 elsewhere.
fn launcher_for(target: &str) -> Result<Option<PathBuf>, String> {
    let arch = target.split('-').next().unwrap_or_default();
    if arch == std::env::consts::ARCH {
        return Ok(None);
    }
    if arch == "aarch64" {
        let found = std::env::var_os("PATH").and_then(|p| {
            std::env::split_paths(&p)
                .map(|d| d.join("qemu-aarch64"))
                .find(|q| q.is_file())
        });
        return found
            .map(Some)
            .ok_or_else(|| "not run: qemu-aarch64 is not on PATH".to_string());
    }
    Err(format!("not run: no way to run {arch} here"))
}

/// Starts a cfmpc build with the bundle's config and asks it for its versions.
fn probe_cfmpc(dir: &Path, file: &str, target: &str, config: &str) -> Result<String, ExportError> {
    let launcher = match launcher_for(target) {
        Ok(l) => l,
        Err(why) => return Ok(why),
    };
    let binary = dir.join(file);
    let mut client = CfmpcClient::spawn_via(
        launcher.as_deref(),
        &binary,
        &dir.join(config),
        PROBE_TIMEOUT,
    )
    .map_err(|e| file_error(&binary, e.to_string()))?;
    let reply = client
        .probe()
        .map_err(|e| file_error(&binary, format!("no probe reply: {e}")))?;
    let v: serde_json::Value = serde_json::from_str(&reply)
        .map_err(|e| file_error(&binary, format!("probe reply is not JSON: {e}")))?;
    let version = depthgen_deploy::runtime::protocol::VERSION;
    if v["protocol"] != serde_json::json!(version) {
        return Err(file_error(
            &binary,
            format!("speaks protocol {}, this bundle {version}", v["protocol"]),
        ));
    }
    Ok(format!(
        "answered a probe (cfmpc {}, protocol {})",
        v["cfmpc"], v["protocol"]
    ))
}

/// Reads and checks `manifest.json` of the bundle in `dir`: the format version, and every path
/// it names is a plain path inside the bundle.
pub fn read_manifest(dir: &Path) -> Result<BundleManifest, ExportError> {
    let manifest_path = dir.join("manifest.json");
    let bundle_error = |message: String| ExportError::Bundle {
        path: manifest_path.display().to_string(),
        message,
    };
    let text = std::fs::read_to_string(&manifest_path)
        .map_err(|e| file_error(&manifest_path, e.to_string()))?;
    let manifest: BundleManifest = serde_json::from_str(&text)
        .map_err(|e| bundle_error(format!("not a bundle manifest: {e}")))?;
    if manifest.format_version != BUNDLE_FORMAT {
        return Err(bundle_error(format!(
            "bundle format {} (this depthgen reads {BUNDLE_FORMAT})",
            manifest.format_version
        )));
    }
    let t = &manifest.test;
    let mut named: Vec<&str> = vec![&manifest.decoder.file, &t.frame, &t.decoder_input];
    named.extend(manifest.encoder.as_ref().map(|e| e.file.as_str()));
    named.extend(t.encoder_input.as_deref());
    named.extend(t.features.as_deref());
    named.push(&manifest.cfmpc.config);
    named.extend(manifest.cfmpc.binaries.iter().map(|(_, f)| f.as_str()));
    for name in named
        .into_iter()
        .chain(manifest.files.keys().map(String::as_str))
    {
        bundle_path(dir, name)?;
    }
    check_manifest_numbers(&manifest).map_err(bundle_error)?;
    Ok(manifest)
}

/// The manifest's numbers the drone's perception trusts: the camera (a positive size of at most
/// 8192 px a side, finite intrinsics with fx, fy > 0), the grid (4 x 7), history and stride
/// (1..=64), the camera rate ((0, 1000] Hz where recorded), the bins (positive, finite, increasing).
fn check_manifest_numbers(m: &BundleManifest) -> Result<(), String> {
    let c = &m.camera;
    let camera_ok = c.has_valid_intrinsics() && c.width <= 8192 && c.height <= 8192;
    if !camera_ok {
        return Err(format!(
            "camera {c:?}: expected 1..=8192 px a side and finite intrinsics with fx, fy > 0"
        ));
    }
    if m.grid != (4, 7) {
        return Err(format!("grid {:?}: expected (4, 7)", m.grid));
    }
    for (key, v) in [("history", m.history), ("stride", m.stride)] {
        if !(1..=64).contains(&v) {
            return Err(format!("{key} {v}: expected 1..=64"));
        }
    }
    if m.camera_hz.is_some_and(|r| !(r > 0.0 && r <= 1000.0)) {
        return Err(format!(
            "camera_hz {:?}: expected (0, 1000] Hz",
            m.camera_hz
        ));
    }
    if !depthgen_deploy::collision::bins_are_valid(&m.bins_m) {
        return Err(format!(
            "bins_m {:?}: expected positive, finite, increasing",
            m.bins_m
        ));
    }
    Ok(())
}

/// A bundle-relative path from the manifest: plain names below the bundle, nothing else.
fn bundle_path(dir: &Path, name: &str) -> Result<PathBuf, ExportError> {
    let ok = !name.is_empty()
        && !name.starts_with('/')
        && !name.contains('\\')
        && name
            .split('/')
            .all(|part| !part.is_empty() && part != "." && part != "..");
    if ok {
        Ok(dir.join(name))
    } else {
        Err(ExportError::Bundle {
            path: dir.join("manifest.json").display().to_string(),
            message: format!("file entry {name:?} is not a plain path inside the bundle"),
        })
    }
}

/// What `bundle verify` may do beyond reading.
#[derive(Debug, Clone, Copy, Default)]
pub struct VerifyOptions {
    /// Start each cfmpc build the host can run and ask it for its versions (a program from the
    /// bundle runs: only when the user asks, killed after a hard timeout).
    pub probe_cfmpc: bool,
}

/// Hard limit on a cfmpc probe: no address line, or no reply, within this long kills it.
const PROBE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Checks a bundle: a closed set of plain files (every file listed, nothing else, no links or
/// special files), every file's size and hash, then both graphs run in tract on the test case
/// and give the recorded outputs. The first mismatch is an error naming the file. Nothing from
/// the bundle runs unless `options.probe_cfmpc`.
pub fn verify_bundle(dir: &Path, options: VerifyOptions) -> Result<VerifyReport, ExportError> {
    let manifest = read_manifest(dir)?;
    check_closed_set(dir, &manifest)?;
    let files = HashedFiles::read(dir, &manifest)?;
    let feature_error = match &manifest.encoder {
        Some(enc) => Some(verify_encoder(&files, enc, &manifest.test)?),
        None => None,
    };
    for info in manifest.encoder.iter().chain([&manifest.decoder]) {
        check_graph_facts(&dir.join(&info.file), files.get(&info.file)?, info)?;
    }
    let grid_error_m = verify_decoder(&files, &manifest.decoder, &manifest.test)?;
    let mut cfmpc = Vec::new();
    for (target, file) in &manifest.cfmpc.binaries {
        files.get(file)?;
        files.get(&manifest.cfmpc.config)?;
        let said = if options.probe_cfmpc {
            probe_cfmpc(dir, file, target, &manifest.cfmpc.config)?
        } else {
            "not run: pass --probe-cfmpc to start it (a program from the bundle)".to_string()
        };
        cfmpc.push((target.clone(), said));
    }
    Ok(VerifyReport {
        files: manifest.files.len(),
        grid_error_m,
        feature_error,
        cfmpc,
    })
}

/// The bundle is exactly the manifest and the files it lists: every entry below `dir` is a plain
/// file or folder (a symlink, FIFO, socket or device is refused without being opened), every
/// plain file is listed, and every listed file is a plain file.
fn check_closed_set(dir: &Path, manifest: &BundleManifest) -> Result<(), ExportError> {
    let mut found = std::collections::BTreeSet::new();
    walk_plain_files(dir, "", &mut found)?;
    found.remove("manifest.json");
    found.remove(crate::signing::SIGNATURE_FILE);
    for name in &found {
        if !manifest.files.contains_key(name) {
            return Err(file_error(
                &dir.join(name),
                "not listed in the manifest: a bundle holds only the files it lists (remove it, or export again)",
            ));
        }
    }
    for name in manifest.files.keys() {
        if !found.contains(name) {
            return Err(file_error(
                &dir.join(name),
                "listed in the manifest but not a plain file in the bundle",
            ));
        }
    }
    Ok(())
}

/// Plain files below `dir/prefix` as bundle-relative names; anything else but a folder is an
/// error naming it. Folders nest at most 8 deep.
fn walk_plain_files(
    dir: &Path,
    prefix: &str,
    found: &mut std::collections::BTreeSet<String>,
) -> Result<(), ExportError> {
    let here = dir.join(prefix);
    if prefix.matches('/').count() > 8 {
        return Err(file_error(&here, "folders nest too deep for a bundle"));
    }
    let entries = std::fs::read_dir(&here).map_err(|e| file_error(&here, e.to_string()))?;
    for entry in entries {
        let entry = entry.map_err(|e| file_error(&here, e.to_string()))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else {
            return Err(file_error(&entry.path(), "a file name that is not UTF-8"));
        };
        let rel = if prefix.is_empty() {
            name.to_string()
        } else {
            format!("{prefix}/{name}")
        };
        // symlink_metadata: a link is judged as a link, never followed.
        let kind = entry
            .path()
            .symlink_metadata()
            .map_err(|e| file_error(&entry.path(), e.to_string()))?
            .file_type();
        if kind.is_dir() {
            walk_plain_files(dir, &rel, found)?;
        } else if kind.is_file() {
            found.insert(rel);
        } else {
            let what = if kind.is_symlink() {
                "a symbolic link"
            } else {
                "a special file (FIFO, socket or device)"
            };
            return Err(file_error(
                &entry.path(),
                format!("{what}: a bundle holds plain files only"),
            ));
        }
    }
    Ok(())
}

/// Every file the manifest lists, read and checked against its size and SHA-256.
struct HashedFiles<'a> {
    dir: &'a Path,
    contents: BTreeMap<String, Vec<u8>>,
}

impl<'a> HashedFiles<'a> {
    fn read(dir: &'a Path, manifest: &BundleManifest) -> Result<Self, ExportError> {
        let mut contents: BTreeMap<String, Vec<u8>> = BTreeMap::new();
        for (name, entry) in &manifest.files {
            let path = bundle_path(dir, name)?;
            let bytes = read_at_most(&path, entry.bytes)?;
            if bytes.len() as u64 != entry.bytes {
                return Err(file_error(
                    &path,
                    format!("{} bytes, the manifest says {}", bytes.len(), entry.bytes),
                ));
            }
            let sha = fsio::hex(&Sha256::digest(&bytes));
            if sha != entry.sha256 {
                return Err(file_error(
                    &path,
                    format!(
                        "sha256 {sha}, the manifest says {} (file changed)",
                        entry.sha256
                    ),
                ));
            }
            contents.insert(name.clone(), bytes);
        }
        Ok(Self { dir, contents })
    }

    fn bundle_error(&self, message: String) -> ExportError {
        ExportError::Bundle {
            path: self.dir.join("manifest.json").display().to_string(),
            message,
        }
    }

    /// A hashed file's bytes; a name the manifest does not list is an error.
    fn get(&self, name: &str) -> Result<&Vec<u8>, ExportError> {
        self.contents
            .get(name)
            .ok_or_else(|| self.bundle_error(format!("{name} is not among the hashed files")))
    }

    /// A hashed file of raw little-endian f32 holding exactly the values of `shape`.
    fn values(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, ExportError> {
        // Shapes come from the manifest: an overflowing product is a mismatch, not a panic.
        let count = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .unwrap_or(usize::MAX);
        from_le_bytes(&self.dir.join(name), self.get(name)?, count)
    }
}

/// The file at `path`, read up to one byte beyond the `declared` size (so a larger file shows as
/// a size mismatch without being read whole).
fn read_at_most(path: &Path, declared: u64) -> Result<Vec<u8>, ExportError> {
    use std::io::Read as _;
    let file = std::fs::File::open(path).map_err(|e| file_error(path, e.to_string()))?;
    let mut bytes = Vec::new();
    file.take(declared.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| file_error(path, e.to_string()))?;
    Ok(bytes)
}

/// What the manifest says of a graph, re-derived from its bytes: its operator types (inside
/// TensorRT 8.5's set), opset, input names, that its first input is used by a node (a graph of
/// constants holding the recorded outputs is not a model), and its multiply-accumulates.
fn check_graph_facts(path: &Path, bytes: &[u8], info: &GraphInfo) -> Result<(), ExportError> {
    use prost::Message as _;
    let model = tract_onnx::pb::ModelProto::decode(bytes)
        .map_err(|e| file_error(path, format!("not an ONNX model: {e}")))?;
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| file_error(path, "an ONNX model without a graph"))?;
    let ops: std::collections::BTreeSet<String> =
        graph.node.iter().map(|n| n.op_type.clone()).collect();
    let listed: std::collections::BTreeSet<String> = info.op_types.iter().cloned().collect();
    if ops != listed {
        return Err(file_error(
            path,
            format!("operator types {ops:?}, the manifest lists {listed:?}"),
        ));
    }
    let bad = unsupported_ops(&ops);
    if !bad.is_empty() {
        return Err(file_error(
            path,
            format!("operators outside TensorRT 8.5's set: {bad:?}"),
        ));
    }
    let opset = model
        .opset_import
        .iter()
        .map(|o| o.version)
        .max()
        .unwrap_or(0);
    if opset != info.opset {
        return Err(file_error(
            path,
            format!("opset {opset}, the manifest says {}", info.opset),
        ));
    }
    let inputs: Vec<&str> = graph.input.iter().map(|i| i.name.as_str()).collect();
    let listed_inputs: Vec<&str> = info.inputs.iter().map(|b| b.name.as_str()).collect();
    if inputs != listed_inputs {
        return Err(file_error(
            path,
            format!("inputs {inputs:?}, the manifest lists {listed_inputs:?}"),
        ));
    }
    let first = inputs.first().copied().unwrap_or_default();
    if !graph
        .node
        .iter()
        .any(|n| n.input.iter().any(|i| i == first))
    {
        return Err(file_error(
            path,
            format!("no node reads the input {first:?}: not a model of its input"),
        ));
    }
    let fma = fma_count(bytes, &path.display().to_string())?;
    if fma != info.fma {
        return Err(file_error(
            path,
            format!("{fma} multiply-accumulates, the manifest says {}", info.fma),
        ));
    }
    Ok(())
}

/// The first input's (or output's) shape of a graph.
fn binding_shape(info: &GraphInfo, input: bool) -> Vec<usize> {
    let b = if input { &info.inputs } else { &info.outputs };
    b.first().map(|b| b.shape.clone()).unwrap_or_default()
}

/// The encoder graph in tract on the test input against the recorded features.
fn verify_encoder(
    files: &HashedFiles<'_>,
    enc: &GraphInfo,
    test: &TestCase,
) -> Result<f32, ExportError> {
    let (Some(input_name), Some(features_name)) = (&test.encoder_input, &test.features) else {
        return Err(files.bundle_error("an encoder without its test input and features".into()));
    };
    let in_shape = binding_shape(enc, true);
    let input = files.values(input_name, &in_shape)?;
    let recorded = files.values(features_name, &binding_shape(enc, false))?;
    let model = OnnxModel::load(files.get(&enc.file)?, &enc.file)?;
    let out = model.run(&[(&in_shape, &input)])?;
    let features = out.into_iter().next().map(|(_, v)| v).unwrap_or_default();
    let e = max_abs_diff(&features, &recorded);
    let path = files.dir.join(&enc.file);
    if e.is_nan() || e > FEATURE_TOLERANCE {
        return Err(file_error(
            &path,
            format!("features differ from the recorded ones by {e}"),
        ));
    }
    reads_its_input(&model, (&in_shape, &input), 0, &features, &path)?;
    Ok(e)
}

/// Smallest change of a graph's output between the test input and the same values reversed
/// (every axis at once) that counts as reading the input. A trained network's outputs move by
/// orders of magnitude more; a graph of constants, or one that multiplies its input by zero,
/// moves by exactly nothing.
const INPUT_RESPONSE_MIN: f32 = 1e-5;

/// Refuses a graph whose output `output` (`seen` on the test input) does not change when the
/// test input is reversed: it ignores its input, whatever its ops and parameters say.
fn reads_its_input(
    model: &OnnxModel,
    (shape, input): (&[usize], &[f32]),
    output: usize,
    seen: &[f32],
    path: &Path,
) -> Result<(), ExportError> {
    let reversed: Vec<f32> = input.iter().rev().copied().collect();
    let outputs = model.run(&[(shape, &reversed)])?;
    let other = outputs
        .get(output)
        .map(|(_, v)| v.as_slice())
        .unwrap_or_default();
    let change = max_abs_diff(seen, other);
    if change.is_nan() || change < INPUT_RESPONSE_MIN {
        return Err(file_error(
            path,
            format!(
                "output {output} does not change with the input ({change} between the test \
                 input and the same values reversed): a graph that ignores its input"
            ),
        ));
    }
    Ok(())
}

/// The decoder graph in tract on the test input against the recorded grid.
fn verify_decoder(
    files: &HashedFiles<'_>,
    dec: &GraphInfo,
    test: &TestCase,
) -> Result<f32, ExportError> {
    let in_shape = binding_shape(dec, true);
    let input = files.values(&test.decoder_input, &in_shape)?;
    let model = OnnxModel::load(files.get(&dec.file)?, &dec.file)?;
    let outputs = model.run(&[(&in_shape, &input)])?;
    let grid_at = dec
        .outputs
        .iter()
        .position(|b| b.name == crate::decoder::GRID_OUTPUT);
    let (grid_at, grid) = grid_at
        .and_then(|i| Some((i, outputs.get(i)?.1.clone())))
        .ok_or_else(|| files.bundle_error("decoder.onnx has no grid output".into()))?;
    let grid_error_m = max_abs_diff(&grid, &test.expected_grid);
    let path = files.dir.join(&dec.file);
    if grid_error_m.is_nan() || grid_error_m > GRID_TOLERANCE_M {
        return Err(file_error(
            &path,
            format!("grid differs from the recorded one by {grid_error_m} m"),
        ));
    }
    reads_its_input(&model, (&in_shape, &input), grid_at, &grid, &path)?;
    Ok(grid_error_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{Elem, GraphBuilder};

    /// y = x * scale + offset over a [1, 2, 3] input, as an ONNX graph in tract.
    fn affine_graph(scale: f32) -> OnnxModel {
        let mut g = GraphBuilder::new("affine");
        let x = g.input("x", Elem::F32, &[1, 2, 3]);
        let s = g.scalar("scale", scale).unwrap();
        let offset = g
            .constant("offset", &[1, 2, 3], &[0.5, 1.0, 2.0, 3.0, 4.0, 5.0], true)
            .unwrap();
        let scaled = g.op("Mul", "scaled", &[&x, &s], &[]);
        let y = g.op("Add", "y", &[&scaled, &offset], &[]);
        g.output(&y, Elem::F32, &[1, 2, 3]);
        OnnxModel::load(&g.finish("test").bytes, "graph.onnx").unwrap()
    }

    #[test]
    fn a_graph_that_multiplies_its_input_by_zero_is_refused() {
        let input = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let shape = [1, 2, 3];
        for (scale, reads) in [(0.0, false), (1e-3, true), (1.0, true)] {
            let model = affine_graph(scale);
            let seen = model.run(&[(&shape, &input)]).unwrap().remove(0).1;
            let got = reads_its_input(&model, (&shape, &input), 0, &seen, Path::new("d.onnx"));
            assert_eq!(got.is_ok(), reads, "scale {scale}: {got:?}");
            if let Err(e) = got {
                let msg = e.to_string();
                assert!(
                    msg.contains("d.onnx") && msg.contains("ignores its input"),
                    "{msg}"
                );
            }
        }
    }
}
