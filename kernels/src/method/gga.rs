//! Geometry-guided correspondences between the views of a batch (docs/method.md §5):
//! sampling grids g_{b←j}, visibility v_{b←j} and the geometry-aware mask M_G at one
//! attention resolution (`glsl/method/gga/{geometry,mask}.comp`). Cameras come from the
//! rasteriser's camera table (rows of [`crate::render::splat::CameraRow`]), so one table serves
//! the renderer and the correspondences.
use crate::render::splat::CAMERA_STRIDE;
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GeometryPush {
    n_views: u32,
    res: u32,
    height: u32,
    width: u32,
    occlusion: u32,
}

/// [`GeometryPush`] after the addresses of the cameras, the view indices and the depths
/// (variant `bda`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GeometryBdaPush {
    addr: [u64; 3],
    base: GeometryPush,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MaskPush {
    n_views: u32,
    res: u32,
}

/// The outputs of [`Correspondences::record`] at one resolution.
#[derive(Debug, Clone)]
pub struct Correspondences {
    /// Tokens per side.
    pub res: usize,
    /// `[N, N, res, res, 2]`: g_{b←j} in align-corners [−1, 1] coordinates (0 where not visible).
    pub grid: Tensor,
    /// `[N, N, res, res]`: v_{b←j} as 0/1.
    pub visible: Tensor,
    /// `[N, res, res]`: M_G.
    pub mask: Tensor,
}

fn check(t: &Tensor, shape: &[usize], dtype: DType) -> Result<()> {
    if t.shape() != shape || t.dtype() != dtype {
        return Err(EngineError::Tensor {
            tensor: t.name().into(),
            reason: format!("expected {dtype:?} {shape:?}, got {:?} {:?}", t.dtype(), t.shape()),
        });
    }
    Ok(())
}

impl Correspondences {
    /// Transient outputs (activations of one replay), named `{name}.grid` etc.
    pub fn transient(g: &Graph, name: &str, n_views: usize, res: usize) -> Correspondences {
        let d = g.device();
        let (n, r) = (n_views, res);
        Correspondences {
            res,
            grid: Tensor::transient(d, &format!("{name}.grid"), &[n, n, r, r, 2], DType::F32),
            visible: Tensor::transient(d, &format!("{name}.visible"), &[n, n, r, r], DType::F32),
            mask: Tensor::transient(d, &format!("{name}.mask"), &[n, r, r], DType::F32),
        }
    }

    /// Persistent outputs (for probes and traces that the host reads).
    pub fn persistent(g: &Graph, name: &str, n_views: usize, res: usize) -> Result<Correspondences> {
        let d = g.device();
        let (n, r) = (n_views, res);
        Ok(Correspondences {
            res,
            grid: Tensor::new(d, &format!("{name}.grid"), &[n, n, r, r, 2], DType::F32)?,
            visible: Tensor::new(d, &format!("{name}.visible"), &[n, n, r, r], DType::F32)?,
            mask: Tensor::new(d, &format!("{name}.mask"), &[n, r, r], DType::F32)?,
        })
    }

    /// Adds the grid/visibility and mask nodes. `cameras` is the `[C, CAMERA_STRIDE]`
    /// table, `views` the `[N]` u32 camera index of each view, `depth` the `[N, H, W]`
    /// rendered z-depth (≤ 0 where invalid).
    pub fn record(&self, g: &mut Graph, name: &str, cameras: &Tensor, views: &Tensor, depth: &Tensor, occlusion: bool) -> Result<()> {
        let dev = g.device().clone();
        if cameras.shape().len() != 2 || cameras.shape()[1] != CAMERA_STRIDE || cameras.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: cameras.name().into(),
                reason: format!("camera table must be f32 [C, {CAMERA_STRIDE}], is {:?} {:?}", cameras.dtype(), cameras.shape()),
            });
        }
        let n = views.len();
        let res = self.res;
        check(views, &[n], DType::U32)?;
        if depth.shape().len() != 3 || depth.shape()[0] != n || depth.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: depth.name().into(),
                reason: format!("depth must be f32 [{n}, H, W], is {:?} {:?}", depth.dtype(), depth.shape()),
            });
        }
        if res == 0 {
            return Err(EngineError::Tensor { tensor: self.grid.name().into(), reason: "resolution 0".into() });
        }
        check(&self.grid, &[n, n, res, res, 2], DType::F32)?;
        check(&self.visible, &[n, n, res, res], DType::F32)?;
        check(&self.mask, &[n, res, res], DType::F32)?;
        let (h, w) = (depth.shape()[1], depth.shape()[2]);
        // On CPU devices the inputs are read by address (see the shader's GEO_BDA).
        let bda = crate::cpu_forms(&dev) && dev.addressable_buffers();
        let k = dev.kernel("method/gga/geometry", if bda { "bda" } else { "" }, &[])?;
        let push = GeometryPush { n_views: n as u32, res: res as u32, height: h as u32, width: w as u32, occlusion: u32::from(occlusion) };
        let total = (n * n * res * res) as u64;
        let node = format!("{name}.geometry");
        let groups = groups_1d(total.div_ceil(64));
        let outs = [("grid", self.grid.write()), ("vis", self.visible.write())];
        let ins = [("cams", cameras.read()), ("views", views.read()), ("depth", depth.read())];
        let bp = GeometryBdaPush { addr: [0; 3], base: push, pad: 0 };
        crate::dispatch_ops(g, &node, &k, groups, bda.then_some(&bp), &push, &ins, &outs)?;
        let km = dev.kernel("method/gga/mask", "", &[])?;
        let mp = MaskPush { n_views: n as u32, res: res as u32 };
        g.dispatch(
            &format!("{name}.mask"),
            &km,
            groups_1d(((n * res * res) as u64).div_ceil(64)),
            &mp,
            &[("vis", self.visible.read()), ("mask", self.mask.write())],
        )
    }
}
