//! Running an exported ONNX file in tract (optimised plan, CPU): how export and `bundle verify`
//! check a graph, and the CPU timing figures of the closing notes.

use tract_onnx::prelude::*;

use crate::ExportError;

/// One output: shape and row-major values.
pub type Output = (Vec<usize>, Vec<f32>);

/// A loaded, optimised ONNX model.
#[derive(Debug)]
pub struct OnnxModel {
    plan: Arc<TypedRunnableModel>,
    /// The file the graph came from, for errors.
    what: String,
    inputs: Vec<Binding>,
}

/// A graph input: its name and its declared shape (`None`: a symbolic dimension).
#[derive(Debug, Clone, PartialEq)]
struct Binding {
    name: String,
    shape: Vec<Option<usize>>,
}

impl Binding {
    fn accepts(&self, shape: &[usize]) -> bool {
        self.shape.len() == shape.len()
            && self
                .shape
                .iter()
                .zip(shape)
                .all(|(want, got)| want.is_none_or(|w| w == *got))
    }

    fn declared(&self) -> String {
        let dims: Vec<String> = self
            .shape
            .iter()
            .map(|d| d.map_or("?".to_owned(), |d| d.to_string()))
            .collect();
        format!("[{}]", dims.join(", "))
    }
}

/// The inputs of an optimised model, in binding order.
fn bindings(model: &TypedModel) -> Result<Vec<Binding>, TractError> {
    model
        .input_outlets()?
        .iter()
        .map(|outlet| {
            let fact = model.outlet_fact(*outlet)?;
            let shape = fact
                .shape
                .iter()
                .map(|d| d.to_i64().ok().and_then(|d| usize::try_from(d).ok()))
                .collect();
            Ok(Binding {
                name: model.node(outlet.node).name.clone(),
                shape,
            })
        })
        .collect()
}

fn tract_error(context: &str) -> impl Fn(TractError) -> ExportError + '_ {
    move |e| ExportError::Tract(format!("{context}: {e:#}"))
}

impl OnnxModel {
    /// Parses and optimises ONNX bytes; `what` names the file in errors.
    pub fn load(bytes: &[u8], what: &str) -> Result<Self, ExportError> {
        let model = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .map_err(tract_error(what))?;
        let plan = model
            .into_optimized()
            .and_then(IntoRunnable::into_runnable)
            .map_err(tract_error(what))?;
        let inputs = bindings(plan.model()).map_err(tract_error(what))?;
        Ok(Self {
            plan,
            what: what.to_owned(),
            inputs,
        })
    }

    /// Runs the model on f32 inputs (shape, values) in binding order; returns every output as
    /// (shape, values). An input of another shape than the graph declares is refused naming
    /// the file, the binding and both shapes.
    pub fn run(&self, inputs: &[(&[usize], &[f32])]) -> Result<Vec<Output>, ExportError> {
        self.check_inputs(inputs)?;
        let tensors: TVec<TValue> = inputs
            .iter()
            .map(|(shape, values)| {
                tract_ndarray::ArrayD::from_shape_vec(shape.to_vec(), values.to_vec())
                    .map(|a| Tensor::from(a).into_tvalue())
                    .map_err(|e| {
                        ExportError::Tract(format!("{}: input of shape {shape:?}: {e}", self.what))
                    })
            })
            .collect::<Result<_, _>>()?;
        let outputs = self
            .plan
            .run(tensors)
            .map_err(|e| ExportError::Tract(format!("{}: running the graph: {e:#}", self.what)))?;
        outputs
            .iter()
            .map(|t| {
                let view = t.to_plain_array_view::<f32>().map_err(|e| {
                    ExportError::Tract(format!("{}: output is not f32: {e:#}", self.what))
                })?;
                Ok((view.shape().to_vec(), view.iter().copied().collect()))
            })
            .collect()
    }

    /// The declared input shapes, e.g. `input [1, 136, 240, 3]`, for messages.
    pub fn describe_inputs(&self) -> String {
        let each: Vec<String> = self
            .inputs
            .iter()
            .map(|b| format!("'{}' {}", b.name, b.declared()))
            .collect();
        each.join(", ")
    }

    fn check_inputs(&self, inputs: &[(&[usize], &[f32])]) -> Result<(), ExportError> {
        if inputs.len() != self.inputs.len() {
            return Err(ExportError::Tract(format!(
                "{}: {} inputs given, the graph has {} ({})",
                self.what,
                inputs.len(),
                self.inputs.len(),
                self.describe_inputs()
            )));
        }
        for (i, ((shape, _), binding)) in inputs.iter().zip(&self.inputs).enumerate() {
            if !binding.accepts(shape) {
                return Err(ExportError::Tract(format!(
                    "{}: input '{}' (binding {i}) is {shape:?}, the graph declares {}",
                    self.what,
                    binding.name,
                    binding.declared()
                )));
            }
        }
        Ok(())
    }
}

/// Multiply-accumulates of one run of an ONNX model, summed over its operators' costs in tract's
/// decluttered graph (convolutions, matrix products; element-wise work is not counted).
pub fn fma_count(bytes: &[u8], what: &str) -> Result<u64, ExportError> {
    let model = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .and_then(InferenceModelExt::into_typed)
        .and_then(TypedModel::into_decluttered)
        .map_err(tract_error(what))?;
    let mut total: u64 = 0;
    for id in model.eval_order().map_err(tract_error(what))? {
        let node = model.node(id);
        let facts = model.node_input_facts(id).map_err(tract_error(what))?;
        for (cost, count) in node.op.cost(&facts).map_err(tract_error(what))? {
            if matches!(cost, tract_onnx::tract_core::ops::Cost::FMA(_)) {
                total += count.to_i64().map_or(0, |c| c.max(0) as u64);
            }
        }
    }
    Ok(total)
}
