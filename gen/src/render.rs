use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::GenError;
use crate::world::ZFAR_M;

/// Offscreen RGB + depth of one model camera. MSAA is off (offsamples = 0 in the MJCF) so every
/// depth pixel is the exact surface depth; not Send (OpenGL context): one per worker thread.
pub struct CameraRenderer {
    renderer: MjRenderer,
    width: usize,
    height: usize,
}

impl std::fmt::Debug for CameraRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CameraRenderer({}x{})", self.width, self.height)
    }
}

/// The hint shown when no EGL display can be opened.
pub const EGL_HINT: &str = "offscreen rendering needs EGL: on Debian/Ubuntu install libegl1 \
libegl-mesa0 libgl1-mesa-dri (scripts/bootstrap.sh does), or NVIDIA's EGL on a GPU machine";

impl CameraRenderer {
    /// A renderer of `width` x `height` looking through the model camera `camera_id`.
    pub fn new(
        model: &MjModel,
        camera_id: usize,
        width: u32,
        height: u32,
    ) -> Result<Self, GenError> {
        let renderer = MjRenderer::builder()
            .width(width)
            .height(height)
            .rgb(true)
            .depth(true)
            .camera(MjvCamera::new_fixed(camera_id))
            .build(model)
            .map_err(|e| GenError::Render(format!("{e} ({e:?}); {EGL_HINT}")))?;
        Ok(Self {
            renderer,
            width: width as usize,
            height: height as usize,
        })
    }

    /// Renders the current state of `data` into `rgb` (row-major RGB, top row first) and `depth`
    /// (metric z along the optical axis, +inf where nothing is within the far plane).
    pub fn render<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        rgb: &mut Vec<u8>,
        depth: &mut Vec<f32>,
    ) -> Result<(), GenError> {
        self.renderer
            .sync_data(data)
            .map_err(|e| GenError::Render(e.to_string()))?;
        self.renderer
            .render()
            .map_err(|e| GenError::Render(e.to_string()))?;
        rgb.clear();
        rgb.extend_from_slice(self.renderer.rgb_flat().expect("rgb rendering is enabled"));
        let far = (ZFAR_M * 0.999) as f32;
        depth.clear();
        depth.extend(
            self.renderer
                .depth_flat()
                .expect("depth rendering is enabled")
                .iter()
                .map(|&z| if z >= far { f32::INFINITY } else { z }),
        );
        debug_assert_eq!(depth.len(), self.width * self.height);
        Ok(())
    }
}
