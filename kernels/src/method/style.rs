//! Small device-side ops of the stylisation iteration (`glsl/method/style/*.comp`): the view
//! schedule, per-iteration history rows, the brightness guard, cached-row gathers and
//! latent noise. Each reads the iteration index from a device counter (the Adam step
//! count), so one recorded command buffer serves every iteration.
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Spec, Tensor};

/// Histogram bins of the brightness guard (resolution 1/4096 of the percentile).
pub const BRIGHTNESS_BINS: usize = 4096;

fn want(t: &Tensor, dtype: DType, len: Option<usize>, what: &str) -> Result<()> {
    if t.dtype() != dtype || len.is_some_and(|l| t.len() != l) {
        return Err(EngineError::Tensor {
            tensor: t.name().into(),
            reason: format!(
                "{what}: expected {dtype:?}{}, got {:?} {:?}",
                len.map_or(String::new(), |l| format!(" of {l} elements")),
                t.dtype(),
                t.shape()
            ),
        });
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SchedulePush {
    slots: u32,
    rows: u32,
}

/// `views[s] = schedule[min(step, rows−1)·slots + s]`: `schedule` u32 `[rows, slots]`,
/// `step` u32 `[1]`, `views` u32 `[slots]`.
pub fn schedule_views(g: &mut Graph, name: &str, schedule: &Tensor, step: &Tensor, views: &Tensor) -> Result<()> {
    let slots = views.len();
    want(views, DType::U32, None, "views")?;
    want(step, DType::U32, Some(1), "step")?;
    want(schedule, DType::U32, None, "schedule")?;
    if slots == 0 || schedule.len() % slots != 0 || schedule.is_empty() {
        return Err(EngineError::Tensor { tensor: schedule.name().into(), reason: format!("must hold whole rows of {slots} views") });
    }
    let k = g.device().kernel("method/style/schedule", "", &[])?;
    let push = SchedulePush { slots: slots as u32, rows: (schedule.len() / slots) as u32 };
    g.dispatch(
        name,
        &k,
        [slots.div_ceil(64) as u32, 1, 1],
        &push,
        &[("schedule", schedule.read()), ("step_", step.read()), ("views", views.write())],
    )
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RecordPush {
    k: u32,
    col: u32,
    stride: u32,
    rows: u32,
    step_offset: u32,
}

/// `hist[t, col..col+len(src)] = src` with `t = step − step_offset` (`hist` f32
/// `[rows, stride]`); rows past the end are not written.
pub fn record_row(g: &mut Graph, name: &str, src: &Tensor, step: &Tensor, hist: &Tensor, col: usize, step_offset: u32) -> Result<()> {
    want(src, DType::F32, None, "history source")?;
    want(step, DType::U32, Some(1), "step")?;
    want(hist, DType::F32, None, "history")?;
    let [rows, stride] = match hist.shape() {
        [r, s] => [*r, *s],
        _ => return Err(EngineError::Tensor { tensor: hist.name().into(), reason: "history must be [rows, columns]".into() }),
    };
    if col + src.len() > stride {
        return Err(EngineError::Tensor {
            tensor: src.name().into(),
            reason: format!("columns {col}..{} exceed the history's {stride}", col + src.len()),
        });
    }
    let k = g.device().kernel("method/style/record", "", &[])?;
    let push = RecordPush { k: src.len() as u32, col: col as u32, stride: stride as u32, rows: rows as u32, step_offset };
    g.dispatch(
        name,
        &k,
        [src.len().div_ceil(64) as u32, 1, 1],
        &push,
        &[("src", src.read()), ("step_", step.read()), ("hist", hist.write())],
    )
}

/// Options of [`brightness_guard`] (docs/method.md §6).
#[derive(Debug, Clone, Copy)]
pub struct GuardConfig {
    /// Off: the factor is always 1.
    pub enabled: bool,
    /// First and last 1-based iteration at which the guard may fire (1, 299).
    pub first: u32,
    /// See `first`.
    pub last: u32,
    /// Percentile (0.85) used for both the per-view and the over-views statistic.
    pub quantile: f32,
    /// Fires when the statistic exceeds this (0.9).
    pub threshold: f32,
    /// Multiplies every SH coefficient by this when it fires (0.8).
    pub scale: f32,
}

impl Default for GuardConfig {
    fn default() -> Self {
        GuardConfig { enabled: true, first: 1, last: 299, quantile: 0.85, threshold: 0.9, scale: 0.8 }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct HistPush {
    pixels: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GuardPush {
    views: u32,
    first: u32,
    last: u32,
    threshold: f32,
    scale: f32,
    q: f32,
    enabled: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ScaleByPush {
    n: u32,
    index: u32,
    stride: u32,
}

/// The brightness guard: from `image` (`[N, 3, H, W]`, clamped to [0, 1] inside) and
/// the step count (after this iteration's Adam step, i.e. the 1-based iteration), writes
/// `out = (statistic, factor)` (f32 `[2]`) and multiplies each tensor of `params` by the
/// factor. `hist` is u32 scratch `[N, BRIGHTNESS_BINS]`.
pub fn brightness_guard(
    g: &mut Graph,
    name: &str,
    image: &Tensor,
    step: &Tensor,
    hist: &Tensor,
    out: &Tensor,
    params: &[&Tensor],
    cfg: &GuardConfig,
) -> Result<()> {
    let s = image.shape();
    if s.len() != 4 || s[1] != 3 || image.dtype() != DType::F32 {
        return Err(EngineError::Tensor { tensor: image.name().into(), reason: format!("expected f32 [N, 3, H, W], got {s:?}") });
    }
    let (n, pixels) = (s[0], s[2] * s[3]);
    if n > 64 {
        return Err(EngineError::Tensor { tensor: image.name().into(), reason: "the brightness guard takes at most 64 views".into() });
    }
    want(hist, DType::U32, Some(n * BRIGHTNESS_BINS), "brightness histogram")?;
    want(out, DType::F32, Some(2), "brightness guard output")?;
    want(step, DType::U32, Some(1), "step")?;
    let dev = g.device().clone();
    let bins = [("BINS", Spec::U32(BRIGHTNESS_BINS as u32))];
    g.fill(&format!("{name}.hist.clear"), hist.range(), 0)?;
    let kh = dev.kernel("method/style/brightness_hist", "", &bins)?;
    let mut groups = groups_1d(pixels.div_ceil(256) as u64);
    groups[2] = n as u32;
    g.dispatch(
        &format!("{name}.hist"),
        &kh,
        groups,
        &HistPush { pixels: pixels as u32 },
        &[("img", image.read()), ("hist", hist.write())],
    )?;
    let kg = dev.kernel("method/style/brightness_guard", "", &bins)?;
    let push = GuardPush {
        views: n as u32,
        first: cfg.first,
        last: cfg.last,
        threshold: cfg.threshold,
        scale: cfg.scale,
        q: cfg.quantile,
        enabled: u32::from(cfg.enabled),
    };
    g.dispatch(&format!("{name}.decide"), &kg, [1, 1, 1], &push, &[("hist", hist.read()), ("step_", step.read()), ("out_", out.write())])?;
    let ks = dev.kernel("method/style/scale_by", "", &[])?;
    for (i, p) in params.iter().enumerate() {
        want(p, DType::F32, None, "guarded parameter")?;
        let max = crate::max_binding_elems(&dev, DType::F32, 1);
        for (ci, start) in (0..p.len()).step_by(max).enumerate() {
            let len = max.min(p.len() - start);
            let range = dstyle_engine::Bound { range: p.elem_range(start, len)?, access: dstyle_engine::Access::Write };
            let groups = crate::stream_groups(len, 256);
            g.dispatch(
                &format!("{name}.apply.{i}.{ci}"),
                &ks,
                [groups as u32, 1, 1],
                &ScaleByPush { n: len as u32, index: 1, stride: 256 * groups as u32 },
                &[("x", range), ("factor", out.read())],
            )?;
        }
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GatherPush {
    len: u32,
    first: u32,
    rows: u32,
}

/// `out[s] = rows of the camera views[s]` from a table split into chunks: `chunks[c]`
/// holds rows `first_c ..` (`[rows_c, len]`), `out` is `[slots, len]`.
pub fn gather_rows(g: &mut Graph, name: &str, chunks: &[(usize, Tensor)], views: &Tensor, out: &Tensor) -> Result<()> {
    want(views, DType::U32, None, "views")?;
    want(out, DType::F32, None, "gather output")?;
    let slots = views.len();
    if slots == 0 || out.len() % slots != 0 {
        return Err(EngineError::Tensor { tensor: out.name().into(), reason: format!("must hold {slots} rows") });
    }
    let len = out.len() / slots;
    let k = g.device().kernel("method/style/gather_rows", "", &[])?;
    for (ci, (first, t)) in chunks.iter().enumerate() {
        want(t, DType::F32, None, "cache chunk")?;
        if t.len() % len != 0 {
            return Err(EngineError::Tensor { tensor: t.name().into(), reason: format!("rows of {len} floats expected") });
        }
        let mut groups = groups_1d(len.div_ceil(256) as u64);
        groups[2] = slots as u32;
        let push = GatherPush { len: len as u32, first: *first as u32, rows: (t.len() / len) as u32 };
        g.dispatch(&format!("{name}.{ci}"), &k, groups, &push, &[("table", t.read()), ("views", views.read()), ("out_", out.write())])?;
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct NoisePush {
    n: u32,
    seed: u32,
    sigma: f32,
}

/// `out = sigma · ε` with ε standard normal, a function of (seed, step, index) only.
pub fn noise(g: &mut Graph, name: &str, step: &Tensor, out: &Tensor, seed: u32, sigma: f32) -> Result<()> {
    want(step, DType::U32, Some(1), "step")?;
    want(out, DType::F32, None, "noise")?;
    let k = g.device().kernel("method/style/noise", "", &[])?;
    let push = NoisePush { n: out.len() as u32, seed, sigma };
    g.dispatch(name, &k, groups_1d(out.len().div_ceil(256) as u64), &push, &[("step_", step.read()), ("out_", out.write())])
}
