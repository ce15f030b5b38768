//! Export for the drone: the encoder and decoder as ONNX graphs inside TensorRT 8.5's operator
//! set, verified by running them in tract, and the deployment bundle (manifest with hashes, test
//! frame with its expected grid, engine build script) with its verifier.

/// The deployment bundle: writing it and verifying it.
pub mod bundle;
/// `decoder.onnx` from a trained run (batch norm folded, ReLU6 as Clip).
pub mod decoder;
/// `encoder.onnx` from the Depth-Anything weights (baked position embeddings, LayerNorm decomposed).
pub mod encoder;
/// The one ONNX graph builder every model is written with.
pub mod graph;
/// A bundle as CPU perception: frames -> grid through its graphs in tract.
pub mod perception;
/// Running ONNX files in tract.
pub mod run;
/// Signed bundles (minisign-compatible Ed25519).
pub mod signing;

/// Errors of export, naming what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("weights: {0}")]
    Weights(String),
    #[error("shape: {0}")]
    Shape(String),
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("tract: {0}")]
    Tract(String),
    #[error("bundle {path}: {message}")]
    Bundle { path: String, message: String },
}

/// The ONNX operators TensorRT 8.5's parser supports (onnx-tensorrt `docs/operators.md` for 8.5,
/// the rows marked Y). Every exported graph must stay inside this set.
pub const TENSORRT_8_5_OPS: &[&str] = &[
    "Abs",
    "Acos",
    "Acosh",
    "Add",
    "And",
    "ArgMax",
    "ArgMin",
    "Asin",
    "Asinh",
    "Atan",
    "Atanh",
    "AveragePool",
    "BatchNormalization",
    "Cast",
    "Ceil",
    "Celu",
    "Clip",
    "Concat",
    "Constant",
    "ConstantOfShape",
    "Conv",
    "ConvTranspose",
    "Cos",
    "Cosh",
    "CumSum",
    "DepthToSpace",
    "DequantizeLinear",
    "Div",
    "Dropout",
    "Einsum",
    "Elu",
    "Equal",
    "Erf",
    "Exp",
    "Expand",
    "EyeLike",
    "Flatten",
    "Floor",
    "Gather",
    "GatherElements",
    "GatherND",
    "Gemm",
    "GlobalAveragePool",
    "GlobalLpPool",
    "GlobalMaxPool",
    "Greater",
    "GreaterOrEqual",
    "GRU",
    "HardSigmoid",
    "Identity",
    "If",
    "ImageScaler",
    "InstanceNormalization",
    "IsNaN",
    "LeakyRelu",
    "Less",
    "LessOrEqual",
    "Log",
    "LogSoftmax",
    "Loop",
    "LRN",
    "LSTM",
    "LpNormalization",
    "LpPool",
    "MatMul",
    "Max",
    "MaxPool",
    "Mean",
    "Min",
    "Mul",
    "Neg",
    "Not",
    "Or",
    "Pad",
    "Pow",
    "PRelu",
    "QuantizeLinear",
    "Range",
    "ReduceL1",
    "ReduceL2",
    "ReduceLogSum",
    "ReduceLogSumExp",
    "ReduceMax",
    "ReduceMean",
    "ReduceMin",
    "ReduceProd",
    "ReduceSum",
    "ReduceSumSquare",
    "Relu",
    "Reshape",
    "Resize",
    "RNN",
    "Round",
    "Selu",
    "Shape",
    "Sigmoid",
    "Sign",
    "Sin",
    "Sinh",
    "Size",
    "Slice",
    "Softmax",
    "Softplus",
    "Softsign",
    "SpaceToDepth",
    "Split",
    "Sqrt",
    "Squeeze",
    "Sub",
    "Sum",
    "Tan",
    "Tanh",
    "ThresholdedRelu",
    "Tile",
    "TopK",
    "Transpose",
    "Unsqueeze",
    "Where",
];

/// Operators of `graph` outside [`TENSORRT_8_5_OPS`].
pub fn unsupported_ops<'a>(ops: impl IntoIterator<Item = &'a String>) -> Vec<String> {
    ops.into_iter()
        .filter(|op| !TENSORRT_8_5_OPS.contains(&op.as_str()))
        .cloned()
        .collect()
}
