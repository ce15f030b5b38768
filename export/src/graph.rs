//! One ONNX graph builder for every exported model: named initializers, nodes whose single output
//! carries the node's name (so TensorRT layer names are the ONNX names), typed inputs and outputs,
//! and the layer patterns the models share (linear, convolution, decomposed LayerNorm, GELU).
//! Serialised through tract-onnx's prost types, never by hand.

use std::collections::{BTreeSet, HashSet};

use prost::Message;
use tract_onnx::pb;

use crate::ExportError;

/// The ONNX opset every graph targets: the newest TensorRT 8.5 parses.
pub const OPSET: i64 = 17;
/// The IR version that goes with opset 17.
pub const IR_VERSION: i64 = 8;

/// Element types the graphs use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
}

impl Elem {
    fn onnx(self) -> i32 {
        match self {
            Elem::F32 => pb::tensor_proto::DataType::Float as i32,
            Elem::I64 => pb::tensor_proto::DataType::Int64 as i32,
        }
    }

    /// The name the manifest uses.
    pub fn name(self) -> &'static str {
        match self {
            Elem::F32 => "float32",
            Elem::I64 => "int64",
        }
    }
}

/// A node attribute.
#[derive(Debug, Clone)]
pub enum Attr {
    Int(i64),
    Ints(Vec<i64>),
}

/// A graph input or output: name, element type, static shape.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Binding {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// A graph under construction.
#[derive(Debug)]
pub struct GraphBuilder {
    name: String,
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    inputs: Vec<pb::ValueInfoProto>,
    outputs: Vec<pb::ValueInfoProto>,
    bindings_in: Vec<Binding>,
    bindings_out: Vec<Binding>,
    names: HashSet<String>,
    /// Nodes of decomposed LayerNorms: TensorRT must run them in FP32 (NVIDIA/TensorRT#2564).
    fp32_layers: Vec<String>,
    parameters: usize,
}

fn value_info(name: &str, elem: Elem, shape: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = shape
        .iter()
        .map(|&d| Dimension {
            denotation: String::new(),
            value: Some(Value::DimValue(d as i64)),
        })
        .collect();
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            denotation: String::new(),
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: elem.onnx(),
                shape: Some(pb::TensorShapeProto { dim }),
            })),
        }),
        doc_string: String::new(),
    }
}

impl GraphBuilder {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            nodes: Vec::new(),
            initializers: Vec::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            bindings_in: Vec::new(),
            bindings_out: Vec::new(),
            names: HashSet::new(),
            fp32_layers: Vec::new(),
            parameters: 0,
        }
    }

    /// `name`, or `name.N` when taken: every value name in the graph is unique.
    fn unique(&mut self, name: &str) -> String {
        let mut candidate = name.to_string();
        let mut n = 1;
        while self.names.contains(&candidate) {
            candidate = format!("{name}.{n}");
            n += 1;
        }
        self.names.insert(candidate.clone());
        candidate
    }

    /// Declares a graph input.
    pub fn input(&mut self, name: &str, elem: Elem, shape: &[usize]) -> String {
        let name = self.unique(name);
        self.inputs.push(value_info(&name, elem, shape));
        self.bindings_in.push(Binding {
            name: name.clone(),
            dtype: elem.name().into(),
            shape: shape.to_vec(),
        });
        name
    }

    /// Declares an existing value as a graph output.
    pub fn output(&mut self, value: &str, elem: Elem, shape: &[usize]) {
        self.outputs.push(value_info(value, elem, shape));
        self.bindings_out.push(Binding {
            name: value.to_string(),
            dtype: elem.name().into(),
            shape: shape.to_vec(),
        });
    }

    /// An f32 initializer; `weight` counts it as a model parameter.
    pub fn constant(
        &mut self,
        name: &str,
        dims: &[usize],
        data: &[f32],
        weight: bool,
    ) -> Result<String, ExportError> {
        let count: usize = dims.iter().product();
        if count != data.len() {
            return Err(ExportError::Shape(format!(
                "constant {name}: shape {dims:?} holds {count} values, {} given",
                data.len()
            )));
        }
        if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
            return Err(ExportError::Shape(format!(
                "constant {name}: value {bad} is {} (weights must be finite)",
                data[bad]
            )));
        }
        if weight {
            self.parameters += count;
        }
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        Ok(self.initializer(name, dims, Elem::F32, raw))
    }

    /// An i64 initializer (shapes, axes, indices).
    pub fn constant_i64(&mut self, name: &str, dims: &[usize], data: &[i64]) -> String {
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializer(name, dims, Elem::I64, raw)
    }

    /// Adds an initializer of little-endian `raw` bytes under a unique name.
    fn initializer(&mut self, name: &str, dims: &[usize], elem: Elem, raw: Vec<u8>) -> String {
        let name = self.unique(name);
        self.initializers.push(pb::TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: elem.onnx(),
            name: name.clone(),
            raw_data: raw,
            ..Default::default()
        });
        name
    }

    /// A scalar f32 constant.
    pub fn scalar(&mut self, name: &str, value: f32) -> Result<String, ExportError> {
        self.constant(name, &[], &[value], false)
    }

    /// Adds a node with one output named after the node; returns the output.
    pub fn op(
        &mut self,
        op_type: &str,
        name: &str,
        inputs: &[&str],
        attrs: &[(&str, Attr)],
    ) -> String {
        let name = self.unique(name);
        let attribute = attrs
            .iter()
            .map(|(key, value)| {
                use pb::attribute_proto::AttributeType;
                let mut a = pb::AttributeProto {
                    name: (*key).to_string(),
                    ..Default::default()
                };
                match value {
                    Attr::Int(i) => {
                        a.r#type = AttributeType::Int as i32;
                        a.i = *i;
                    }
                    Attr::Ints(v) => {
                        a.r#type = AttributeType::Ints as i32;
                        a.ints = v.clone();
                    }
                }
                a
            })
            .collect();
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| (*s).to_string()).collect(),
            output: vec![name.clone()],
            name: name.clone(),
            op_type: op_type.to_string(),
            attribute,
            ..Default::default()
        });
        name
    }

    /// Reshape to a static shape (-1 allowed once).
    pub fn reshape(&mut self, name: &str, x: &str, shape: &[i64]) -> String {
        let s = self.constant_i64(&format!("{name}.shape"), &[shape.len()], shape);
        self.op("Reshape", name, &[x, &s], &[])
    }

    pub fn transpose(&mut self, name: &str, x: &str, perm: &[i64]) -> String {
        self.op(
            "Transpose",
            name,
            &[x],
            &[("perm", Attr::Ints(perm.to_vec()))],
        )
    }

    /// x W + b with W stored (in, out) row-major.
    pub fn linear(
        &mut self,
        name: &str,
        x: &str,
        weight_in_out: &[f32],
        bias: &[f32],
    ) -> Result<String, ExportError> {
        let out = bias.len();
        if out == 0 || !weight_in_out.len().is_multiple_of(out) {
            return Err(ExportError::Shape(format!(
                "{name}: weight of {} values does not fit a bias of {out}",
                weight_in_out.len()
            )));
        }
        let w = self.constant(
            &format!("{name}.weight"),
            &[weight_in_out.len() / out, out],
            weight_in_out,
            true,
        )?;
        let b = self.constant(&format!("{name}.bias"), &[out], bias, true)?;
        let y = self.op("MatMul", &format!("{name}.matmul"), &[x, &w], &[]);
        Ok(self.op("Add", name, &[&y, &b], &[]))
    }

    /// 2-D convolution with bias; weight (out, in / groups, k, k); padding k / 2 on every side.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        name: &str,
        x: &str,
        weight: &[f32],
        weight_dims: [usize; 4],
        bias: &[f32],
        stride: usize,
        groups: usize,
        pad: usize,
    ) -> Result<String, ExportError> {
        let w = self.constant(&format!("{name}.weight"), &weight_dims, weight, true)?;
        let b = self.constant(&format!("{name}.bias"), &[weight_dims[0]], bias, true)?;
        let k = weight_dims[2] as i64;
        let (s, p) = (stride as i64, pad as i64);
        Ok(self.op(
            "Conv",
            name,
            &[x, &w, &b],
            &[
                ("kernel_shape", Attr::Ints(vec![k, k])),
                ("strides", Attr::Ints(vec![s, s])),
                ("pads", Attr::Ints(vec![p, p, p, p])),
                ("group", Attr::Int(groups as i64)),
            ],
        ))
    }

    /// ReLU6 as Clip(0, 6).
    pub fn relu6(&mut self, name: &str, x: &str) -> Result<String, ExportError> {
        let lo = self.scalar(&format!("{name}.min"), 0.0)?;
        let hi = self.scalar(&format!("{name}.max"), 6.0)?;
        Ok(self.op("Clip", name, &[x, &lo, &hi], &[]))
    }

    /// LayerNorm over the last axis from primitive ops (TensorRT 8.5 has no LayerNormalization):
    /// (x - mean) / sqrt(var + eps) * gamma + beta. Its nodes are recorded as FP32 layers.
    pub fn layer_norm(
        &mut self,
        name: &str,
        x: &str,
        gamma: &[f32],
        beta: &[f32],
        eps: f32,
    ) -> Result<String, ExportError> {
        let first = self.nodes.len();
        let axes = || vec![("axes", Attr::Ints(vec![-1])), ("keepdims", Attr::Int(1))];
        let mean = self.op("ReduceMean", &format!("{name}.mean"), &[x], &axes());
        let centred = self.op("Sub", &format!("{name}.centre"), &[x, &mean], &[]);
        let square = self.op("Mul", &format!("{name}.square"), &[&centred, &centred], &[]);
        let var = self.op("ReduceMean", &format!("{name}.var"), &[&square], &axes());
        let eps = self.scalar(&format!("{name}.eps"), eps)?;
        let var_eps = self.op("Add", &format!("{name}.var_eps"), &[&var, &eps], &[]);
        let std = self.op("Sqrt", &format!("{name}.std"), &[&var_eps], &[]);
        let normed = self.op("Div", &format!("{name}.normed"), &[&centred, &std], &[]);
        let g = self.constant(&format!("{name}.weight"), &[gamma.len()], gamma, true)?;
        let b = self.constant(&format!("{name}.bias"), &[beta.len()], beta, true)?;
        let scaled = self.op("Mul", &format!("{name}.scale"), &[&normed, &g], &[]);
        let y = self.op("Add", name, &[&scaled, &b], &[]);
        let names: Vec<String> = self.nodes[first..].iter().map(|n| n.name.clone()).collect();
        self.fp32_layers.extend(names);
        Ok(y)
    }

    /// Exact GELU through Erf: 0.5 x (1 + erf(x / sqrt 2)).
    pub fn gelu(&mut self, name: &str, x: &str) -> Result<String, ExportError> {
        let inv_sqrt2 = self.scalar(
            &format!("{name}.inv_sqrt2"),
            std::f32::consts::FRAC_1_SQRT_2,
        )?;
        let one = self.scalar(&format!("{name}.one"), 1.0)?;
        let half = self.scalar(&format!("{name}.half"), 0.5)?;
        let scaled = self.op("Mul", &format!("{name}.div"), &[x, &inv_sqrt2], &[]);
        let erf = self.op("Erf", &format!("{name}.erf"), &[&scaled], &[]);
        let shifted = self.op("Add", &format!("{name}.add"), &[&erf, &one], &[]);
        let xs = self.op("Mul", &format!("{name}.mul"), &[x, &shifted], &[]);
        Ok(self.op("Mul", name, &[&xs, &half], &[]))
    }

    /// Finishes the graph.
    pub fn finish(self, doc: &str) -> ExportedGraph {
        let op_types: BTreeSet<String> = self.nodes.iter().map(|n| n.op_type.clone()).collect();
        let model = pb::ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![pb::OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "depthgen".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: doc.into(),
            graph: Some(pb::GraphProto {
                node: self.nodes,
                name: self.name,
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            ..Default::default()
        };
        ExportedGraph {
            bytes: model.encode_to_vec(),
            op_types,
            inputs: self.bindings_in,
            outputs: self.bindings_out,
            fp32_layers: self.fp32_layers,
            parameters: self.parameters,
        }
    }
}

/// A serialised ONNX model and what the manifest says about it.
#[derive(Debug, Clone)]
pub struct ExportedGraph {
    pub bytes: Vec<u8>,
    pub op_types: BTreeSet<String>,
    pub inputs: Vec<Binding>,
    pub outputs: Vec<Binding>,
    /// Node names TensorRT must keep in FP32.
    pub fp32_layers: Vec<String>,
    /// Scalars in weight initializers (after batch-norm folding).
    pub parameters: usize,
}
