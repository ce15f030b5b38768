//! A flight's MCAP: the controller's view and the drone's state (dataset schemas + `/nmpc/*`).

use std::collections::BTreeMap;
use std::path::Path;

use depthgen_datasets::{DroneState, WriterOptions};
use depthgen_deploy::nmpc::Nmpc;
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::runtime::protocol::CommandMsg;
use serde::Serialize;

use crate::GenError;

/// The controller's view and the drone's state as MCAP (dataset schemas + `/nmpc/*`).
pub(super) struct FlightWriter {
    inner: depthgen_datasets::writer::SequenceWriter,
    state: u16,
    plan: u16,
    reference: u16,
    collision: u16,
    grid: u16,
}

/// `/nmpc/plan`: the predicted path of the current solution.
#[derive(Serialize)]
struct PlanMessage<'a> {
    p: &'a [[f64; 3]],
    v: &'a [[f64; 3]],
}

/// `/nmpc/collision`: smooth c_i per node, obstacles in use, clearance.
#[derive(Serialize)]
struct CollisionMessage<'a> {
    c: &'a [f64],
    c0: f64,
    obstacles: usize,
    min_clearance_m: f64,
}

const PLAN_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcPlan","type":"object","properties":{"p":{"type":"array","description":"predicted positions at the N+1 nodes, m"},"v":{"type":"array","description":"predicted velocities, m/s"}}}"#;
const COLLISION_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcCollision","type":"object","properties":{"c":{"type":"array","items":{"type":"number"},"description":"smooth collision probability per node"},"c0":{"type":"number"},"obstacles":{"type":"integer"},"min_clearance_m":{"type":"number"}}}"#;
const GRID_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.FlightGrid","type":"object","properties":{"grid_m":{"type":"array","items":{"type":"number"},"description":"oracle 4x7 grid of the frame, m"},"d_exact_m":{"type":"number","description":"exact corridor distance of the frame, m"}}}"#;

impl FlightWriter {
    pub(super) fn create(path: &Path) -> Result<Self, GenError> {
        let mut inner =
            depthgen_datasets::writer::SequenceWriter::create(path, &WriterOptions::default())?;
        let state = inner
            .channel_for_topic(depthgen_datasets::messages::topics::STATE)
            .ok_or_else(|| GenError::Encode("no /drone/state channel".into()))?;
        let plan = inner.add_json_channel("/nmpc/plan", "depthgen.NmpcPlan", PLAN_SCHEMA)?;
        let reference =
            inner.add_json_channel("/nmpc/reference", "depthgen.NmpcPlan", PLAN_SCHEMA)?;
        let collision = inner.add_json_channel(
            "/nmpc/collision",
            "depthgen.NmpcCollision",
            COLLISION_SCHEMA,
        )?;
        let grid =
            inner.add_json_channel("/perception/grid", "depthgen.FlightGrid", GRID_SCHEMA)?;
        Ok(Self {
            inner,
            state,
            plan,
            reference,
            collision,
            grid,
        })
    }

    pub(super) fn write_grid(
        &mut self,
        time_ns: u64,
        grid: &[f32],
        d_exact: f64,
    ) -> Result<(), GenError> {
        let msg = serde_json::json!({ "grid_m": grid, "d_exact_m": d_exact });
        Ok(self.inner.write_json(self.grid, time_ns, &msg)?)
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn write_control(
        &mut self,
        time_ns: u64,
        state: &crate::controller::BodyState,
        q: [f64; 4],
        (p_ref, v_ref): ([f64; 3], [f64; 3]),
        (nmpc, cmd): (Option<&Nmpc>, &CommandMsg),
        x_ref: &[State],
        min_clearance: f64,
    ) -> Result<(), GenError> {
        let drone_state = DroneState {
            p: state.p.into(),
            v: state.v.into(),
            q,
            w: state.w.into(),
            p_ref,
            v_ref,
            yaw_ref: 0.0,
            camera_clearance_m: min_clearance,
            segment: 0,
        };
        self.inner.write_json(self.state, time_ns, &drone_state)?;
        // The plan is known where the solver runs in this process.
        if let Some(nmpc) = nmpc {
            let xs = nmpc.predicted_states();
            let p: Vec<[f64; 3]> = xs.iter().map(|x| [x[0], x[1], x[2]]).collect();
            let v: Vec<[f64; 3]> = xs.iter().map(|x| [x[3], x[4], x[5]]).collect();
            self.inner
                .write_json(self.plan, time_ns, &PlanMessage { p: &p, v: &v })?;
        }
        let p: Vec<[f64; 3]> = x_ref.iter().map(|x| [x[0], x[1], x[2]]).collect();
        let v: Vec<[f64; 3]> = x_ref.iter().map(|x| [x[3], x[4], x[5]]).collect();
        self.inner
            .write_json(self.reference, time_ns, &PlanMessage { p: &p, v: &v })?;
        let msg = CollisionMessage {
            c: nmpc.map_or(&[], Nmpc::collision_probabilities),
            c0: f64::from(cmd.collision_probability),
            obstacles: cmd.obstacles as usize,
            min_clearance_m: min_clearance,
        };
        Ok(self.inner.write_json(self.collision, time_ns, &msg)?)
    }

    pub(super) fn finish(self, metadata: BTreeMap<String, String>) -> Result<(), GenError> {
        self.inner.finish("depthgen.fly", metadata)?;
        Ok(())
    }
}
