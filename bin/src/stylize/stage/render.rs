//! Render stage: the iteration's views from the schedule, the splat forward of the
//! optimised colours, and the geometry-guided attention's correspondences at every
//! attention resolution (docs/method.md §5).
use crate::sd::unet::Guidance;
use crate::sd::Result;
use crate::stylize::stages;
use dstyle_engine::{Graph, Tensor};
use dstyle_kernels::method::gga::Correspondences;
use dstyle_kernels::method::style::schedule_views;
use dstyle_kernels::render::splat::Splat;

/// Inputs of [`record_render`].
#[derive(Debug, Clone, Copy)]
pub struct RenderIn<'a> {
    /// The renderer of the optimised scene (its `views`, `image`, `depth_map` are the
    /// iteration's).
    pub splat: &'a Splat,
    /// `[rows, N]` u32 schedule.
    pub schedule: &'a Tensor,
    /// The iteration index (u32 `[1]`): picks the schedule row.
    pub step: &'a Tensor,
    /// Attention resolutions (tokens per side) that need correspondences.
    pub resolutions: &'a [usize],
    /// Also require the depth test for visibility.
    pub occlusion_test: bool,
    /// Keep the correspondences in persistent tensors the host can read.
    pub persistent: bool,
}

/// What the render stage produces besides the splat's own `image` / `depth_map`.
#[derive(Debug)]
pub struct Rendered {
    /// Correspondences per attention resolution, in [`RenderIn::resolutions`] order.
    pub corr: Vec<Correspondences>,
}

impl Rendered {
    /// The UNet's geometry guidance: grid and visibility per resolution.
    pub fn guidance(&self) -> Guidance {
        Guidance { maps: self.corr.iter().map(|cr| (cr.res, cr.grid.clone(), cr.visible.clone())).collect() }
    }
}

/// Records the schedule lookup, the splat forward and the correspondences.
pub fn record_render(g: &mut Graph, x: RenderIn<'_>) -> Result<Rendered> {
    let splat = x.splat;
    schedule_views(&mut g.staged(stages::BOOKKEEPING), "schedule", x.schedule, x.step, &splat.views)?;
    splat.record_forward(&mut g.staged(stages::RENDER))?;
    let mut g = g.staged(stages::CORRESPONDENCES);
    let n = splat.views.len();
    let mut corr = vec![];
    for &r in x.resolutions {
        let name = format!("gga.{r}");
        let cr = if x.persistent { Correspondences::persistent(&g, &name, n, r)? } else { Correspondences::transient(&g, &name, n, r) };
        cr.record(&mut g, &name, &splat.cameras, &splat.views, &splat.depth_map, x.occlusion_test)?;
        corr.push(cr);
    }
    Ok(Rendered { corr })
}
