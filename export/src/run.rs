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
    inputs: usize,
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
        let inputs = model.inputs.len();
        let plan = model
            .into_optimized()
            .and_then(IntoRunnable::into_runnable)
            .map_err(tract_error(what))?;
        Ok(Self { plan, inputs })
    }

    /// Runs the model on f32 inputs (shape, values) in binding order; returns every output as
    /// (shape, values).
    pub fn run(&self, inputs: &[(&[usize], &[f32])]) -> Result<Vec<Output>, ExportError> {
        if inputs.len() != self.inputs {
            return Err(ExportError::Tract(format!(
                "{} inputs given, the model has {}",
                inputs.len(),
                self.inputs
            )));
        }
        let tensors: TVec<TValue> = inputs
            .iter()
            .map(|(shape, values)| {
                tract_ndarray::ArrayD::from_shape_vec(shape.to_vec(), values.to_vec())
                    .map(|a| Tensor::from(a).into_tvalue())
                    .map_err(|e| ExportError::Tract(format!("input of shape {shape:?}: {e}")))
            })
            .collect::<Result<_, _>>()?;
        let outputs = self.plan.run(tensors).map_err(tract_error("run"))?;
        outputs
            .iter()
            .map(|t| {
                let view = t
                    .to_plain_array_view::<f32>()
                    .map_err(tract_error("output"))?;
                Ok((view.shape().to_vec(), view.iter().copied().collect()))
            })
            .collect()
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
