//! Targets stage (docs/method.md §4–§5): the content targets (the original scene's
//! plain self-attention outputs, no gradient), the style targets A^s = softmax(Q K_sᵀ/√d)
//! V_s of the rendered queries on the style's keys, and the loss mask of each layer.
use super::setup::StyleKv;
use super::{taps_f32, Cond};
use crate::sd::unet::Tap;
use crate::sd::{Result, Sd15};
use crate::stylize::stages;
use dstyle_engine::{DType, EngineError, Graph, Tensor};
use dstyle_kernels::autodiff::Net;
use dstyle_kernels::autodiff::Tape;
use dstyle_kernels::core;
use dstyle_kernels::method::gga::Correspondences;
use dstyle_kernels::method::style::{gather_rows, schedule_views};
use dstyle_kernels::nn::attention::{Attention, AttentionIo, Keys};
use dstyle_kernels::render::splat::{Splat, SplatConfig, SplatScene};

/// Where content images come from.
pub enum ContentSource {
    /// Renders of the original colours (a renderer of its own).
    Render(Box<Splat>),
    /// Photos resized to S × S: `[cameras, 3·S·S]` in chunk tensors that each fit one
    /// binding (first row, chunk).
    Photos(Vec<(usize, Tensor)>),
}

impl ContentSource {
    /// A renderer of a frozen copy of the original colours `original_sh` for content
    /// renders inside the iteration; its views follow the schedule like the optimised
    /// renderer's.
    pub fn recomputed(g: &mut Graph, scene: &SplatScene, original_sh: &[f32], x: RecomputedIn<'_>) -> Result<ContentSource> {
        let dev = g.device().clone();
        let mut orig = scene.clone();
        orig.sh = Tensor::new(&dev, "scene.sh.original", scene.sh.shape(), DType::F32)?;
        orig.sh.upload_f32(&dev, original_sh)?;
        let sp = Splat::new(&dev, "content.splat", &orig, x.cameras, x.splat_cfg.clone())?;
        sp.cameras.upload_f32(&dev, x.camera_table)?;
        schedule_views(&mut g.staged(stages::CONTENT), "content.schedule", x.schedule, x.step, &sp.views)?;
        Ok(ContentSource::Render(Box::new(sp)))
    }
}

/// What [`ContentSource::recomputed`] needs besides the scene.
#[derive(Debug, Clone, Copy)]
pub struct RecomputedIn<'a> {
    /// Number of cameras.
    pub cameras: usize,
    /// The renderer's configuration.
    pub splat_cfg: &'a SplatConfig,
    /// The camera table rows.
    pub camera_table: &'a [f32],
    /// `[rows, N]` schedule.
    pub schedule: &'a Tensor,
    /// The iteration index.
    pub step: &'a Tensor,
}

/// Records the content images of `views` as `[N, 3, S, S]` in [0, 1]: renders of the
/// source's renderer (its own `views`) or photos gathered by `views`.
pub fn record_content_images(g: &mut Graph, src: &ContentSource, views: &Tensor, size: usize) -> Result<Tensor> {
    let mut g = g.staged(stages::CONTENT);
    let mut tape = Tape::new();
    let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: false };
    match src {
        ContentSource::Render(splat) => {
            splat.record_forward(net.g)?;
            let img = net.clamp("content.clamp", &splat.image, 0.0, 1.0)?;
            Ok(net.resize_bilinear("content.resize", &img, size, size)?)
        }
        ContentSource::Photos(chunks) => {
            let out = net.tensor_f32("content.photos", &[views.len(), 3, size, size]);
            gather_rows(net.g, "content.photos.gather", chunks, views, &out)?;
            Ok(out)
        }
    }
}

/// Records the content branch on `image` `[N, 3, S, S]` (VAE + UNet, no gradient) and
/// returns every tap (`q`, `out` in f32); a layer's content target is its tap's `out`.
pub fn record_content_taps(g: &mut Graph, sd: &Sd15, cond: &Cond, image: &Tensor) -> Result<Vec<Tap>> {
    let mut g = g.staged(stages::CONTENT);
    let mut tape = Tape::new();
    let mut net = Net { g: &mut g, tape: &mut tape, dtype: sd.dtype(), differentiate: false };
    let z = sd.vae.forward(&mut net, "content.vae", image)?;
    let taps = sd.unet.forward(&mut net, "content.unet", &z, &cond.timestep, &cond.text)?;
    taps_f32(&mut net, taps, 1.0)
}

/// Where the content targets of the views come from.
#[derive(Debug, Clone, Copy)]
pub enum ContentTargets<'a> {
    /// Computed in this graph ([`record_content_taps`]).
    Taps(&'a [Tap]),
    /// The per-camera cache (one chunked table per used layer), gathered by `views`.
    Cached {
        /// Per used layer: `[cameras, len]` chunks.
        tables: &'a [Vec<(usize, Tensor)>],
        /// The iteration's cameras.
        views: &'a Tensor,
    },
}

/// The loss mask of each layer.
#[derive(Debug, Clone, Copy)]
pub enum Masks<'a> {
    /// The geometry-aware mask M_g of the correspondences at the layer's resolution.
    Geometry(&'a [Correspondences]),
    /// All ones (the single-view probe).
    Ones,
}

/// Inputs of [`record_targets`].
#[derive(Debug, Clone, Copy)]
pub struct TargetsIn<'a> {
    /// The differentiated branch's taps (every layer).
    pub taps: &'a [Tap],
    /// The style's keys/values of the used layers.
    pub style: &'a StyleKv,
    /// Content targets.
    pub content: ContentTargets<'a>,
    /// Masks.
    pub masks: Masks<'a>,
}

/// The targets of one used layer, shaped like its tap's `out` `[N, heads, tokens, d]`;
/// `mask` is `[N, tokens]`.
#[derive(Debug, Clone)]
pub struct LayerTargets {
    /// Tap index.
    pub layer: usize,
    /// A^s.
    pub style: Tensor,
    /// The content target.
    pub content: Tensor,
    /// The loss mask.
    pub mask: Tensor,
}

/// Records the style targets and gathers the content targets and masks of every used
/// layer (in [`StyleKv::layers`] order).
pub fn record_targets(g: &mut Graph, x: TargetsIn<'_>) -> Result<Vec<LayerTargets>> {
    let dev = g.device().clone();
    let mut g = g.staged(stages::LOSS);
    let mut out = vec![];
    for (li, &l) in x.style.layers.iter().enumerate() {
        let t = &x.taps[l];
        let (sk, sv) = (&x.style.k[li], &x.style.v[li]);
        let [n, h, nq, d] = [t.q.shape()[0], t.q.shape()[1], t.q.shape()[2], t.q.shape()[3]];
        let per = h * nq * d;
        // Per view: the style's keys/values are one image's, the queries N views'.
        let style = Tensor::transient(&dev, &format!("loss.{l}.style_target"), t.q.shape(), DType::F32);
        let lse = Tensor::transient(&dev, &format!("loss.{l}.style_target.lse"), &[n, h, nq], DType::F32);
        let att = Attention::new(1, h, nq, sk.shape()[2], d);
        for b in 0..n {
            let qb = t.q.view(&format!("{}.view{b}", t.q.name()), b * per, &[1, h, nq, d])?;
            let ob = style.view(&format!("loss.{l}.style_target.view{b}"), b * per, &[1, h, nq, d])?;
            let lb = lse.view(&format!("loss.{l}.style_target.lse.view{b}"), b * h * nq, &[1, h, nq])?;
            let io = AttentionIo { q: &qb, k: sk, v: sv, keys: Keys::Plain { bias: None }, o: &ob, lse: &lb };
            att.forward(&mut g, &format!("loss.{l}.style_target.{b}"), &io)?;
        }
        let content = match x.content {
            ContentTargets::Taps(ct) => ct[l].out.clone(),
            ContentTargets::Cached { tables, views } => {
                let c = Tensor::transient(&dev, &format!("loss.{l}.content_target"), &[n, per], DType::F32);
                gather_rows(&mut g, &format!("loss.{l}.content_target"), &tables[li], views, &c)?;
                c.reshape(t.out.shape())?
            }
        };
        let mask = match x.masks {
            Masks::Geometry(corr) => {
                let cr = corr.iter().find(|cr| cr.res * cr.res == nq).ok_or_else(|| EngineError::Tensor {
                    tensor: t.out.name().into(),
                    reason: format!("no correspondences for {nq} tokens"),
                })?;
                cr.mask.reshape(&[n, nq])?
            }
            Masks::Ones => {
                let m = Tensor::transient(&dev, &format!("loss.{l}.mask"), &[n, nq], DType::F32);
                core::fill(&mut g, &format!("loss.{l}.mask"), &m, 1.0)?;
                m
            }
        };
        out.push(LayerTargets { layer: l, style, content, mask });
    }
    Ok(out)
}
