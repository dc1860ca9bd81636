//! Compute kernels: a reflected shader, its descriptor-set layout and pipeline, created
//! once per (shader, variant, specialization) and shared by every graph of the device.
//! Pipelines go through a `VkPipelineCache` persisted on disk.
use crate::device::{Device, DeviceInfo};
use crate::error::{EngineError, Result, VkResultExt};
use crate::reflect::{reflect, Reflection};
use ash::vk;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// A specialization-constant value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Spec {
    /// Unsigned integer.
    U32(u32),
    /// Signed integer.
    I32(i32),
    /// Boolean.
    Bool(bool),
    /// Float (stored as bits so that the key hashes).
    F32Bits(u32),
}

impl Spec {
    fn bits(self) -> u32 {
        match self {
            Spec::U32(v) => v,
            Spec::I32(v) => v as u32,
            Spec::Bool(b) => u32::from(b),
            Spec::F32Bits(b) => b,
        }
    }
}

/// A compute pipeline with its reflected interface.
pub struct Kernel {
    /// Shader name (`core/gemm`).
    pub name: String,
    /// Variant (`""` = portable).
    pub variant: String,
    /// Reflected interface.
    pub reflection: Reflection,
    /// Workgroup size after specialization.
    pub workgroup_size: [u32; 3],
    pub(crate) pipeline: vk::Pipeline,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) set_layout: vk::DescriptorSetLayout,
    /// Specialization constants and required subgroup size, as created (the warm-up
    /// recreates the pipeline on its helper devices from these).
    pub(crate) spec: Vec<(String, Spec)>,
    pub(crate) subgroup: Option<u32>,
    /// SPIR-V size in words (the warm-up compiles the biggest first).
    pub(crate) code_words: usize,
    /// The driver has compiled its code for dispatch (see [`crate::warmup`]).
    pub(crate) warmed: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Kernel({}{})", self.name, if self.variant.is_empty() { String::new() } else { format!("@{}", self.variant) })
    }
}

impl Kernel {
    /// `name@variant` for messages.
    pub fn label(&self) -> String {
        if self.variant.is_empty() {
            self.name.clone()
        } else {
            format!("{}@{}", self.name, self.variant)
        }
    }

    /// `name@variant spec[k=v,…] subgroup=…` for traces.
    pub(crate) fn describe(&self) -> String {
        let spec_txt: Vec<String> = self.spec.iter().map(|(k, v)| format!("{k}={}", v.bits())).collect();
        format!("{} spec[{}] subgroup={}", self.label(), spec_txt.join(","), self.subgroup.map_or("default".to_string(), |s| s.to_string()))
    }
}

type Key = (String, String, Vec<(String, Spec)>, Option<u32>);

/// The device's kernels and pipeline cache.
pub struct KernelCache {
    cache: vk::PipelineCache,
    path: Mutex<Option<PathBuf>>,
    kernels: Mutex<HashMap<Key, Arc<Kernel>>>,
}

fn cache_path(info: &DeviceInfo, dir: Option<PathBuf>) -> Option<PathBuf> {
    if std::env::var("DSTYLE_PIPELINE_CACHE").is_ok_and(|v| v == "off") {
        return None;
    }
    let dir = dir.or_else(|| {
        std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
            .map(|d| d.join("dstyle-vk"))
    })?;
    let uuid: String = info.pipeline_cache_uuid.iter().map(|b| format!("{b:02x}")).collect();
    Some(dir.join(format!("pipelines-{:04x}-{:04x}-{uuid}.bin", info.vendor_id, info.device_id)))
}

/// `DSTYLE_TRACE_PIPELINES=1`: one stderr line per pipeline created (shader, variant,
/// specialization constants, subgroup size, creation time), to find what dominates a
/// cold first run.
pub(crate) fn trace_pipelines() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("DSTYLE_TRACE_PIPELINES").is_ok_and(|v| !v.is_empty() && v != "0"))
}

impl KernelCache {
    pub(crate) fn new(raw: &ash::Device, info: &DeviceInfo, dir: Option<PathBuf>) -> Result<KernelCache> {
        let path = cache_path(info, dir);
        // The driver validates the header (vendor, device, UUID) and ignores stale data.
        let initial = path.as_ref().and_then(|p| std::fs::read(p).ok()).unwrap_or_default();
        let ci = vk::PipelineCacheCreateInfo::default().initial_data(&initial);
        // SAFETY: valid device; initial data is a byte blob the driver validates.
        let cache = match unsafe { raw.create_pipeline_cache(&ci, None) } {
            Ok(c) => c,
            Err(_) => unsafe { raw.create_pipeline_cache(&vk::PipelineCacheCreateInfo::default(), None) }
                .vk(|| "creating the pipeline cache".into())?,
        };
        Ok(KernelCache { cache, path: Mutex::new(path), kernels: Mutex::new(HashMap::new()) })
    }

    /// Writes the pipeline cache to disk atomically (temporary file, then rename).
    pub(crate) fn save(&self, raw: &ash::Device) {
        let Some(path) = self.path.lock().unwrap().clone() else { return };
        // SAFETY: valid cache.
        let Ok(data) = (unsafe { raw.get_pipeline_cache_data(self.cache) }) else {
            return;
        };
        if let Some(dir) = path.parent() {
            let _ = std::fs::create_dir_all(dir);
        }
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        if std::fs::write(&tmp, &data).is_ok() {
            let _ = std::fs::rename(&tmp, &path);
        }
    }

    /// Number of pipelines created and cached.
    pub(crate) fn len(&self) -> usize {
        self.kernels.lock().unwrap().len()
    }

    /// Stops persisting this cache (the warm-up's helper devices).
    pub(crate) fn forget_path(&self) {
        *self.path.lock().unwrap() = None;
    }

    pub(crate) fn destroy(&self, raw: &ash::Device) {
        self.save(raw);
        let mut k = self.kernels.lock().unwrap();
        for (_, kernel) in k.drain() {
            // SAFETY: the device is idle; graphs holding kernels are gone (they hold the device).
            unsafe {
                raw.destroy_pipeline(kernel.pipeline, None);
                raw.destroy_pipeline_layout(kernel.layout, None);
                raw.destroy_descriptor_set_layout(kernel.set_layout, None);
            }
        }
        // SAFETY: no pipeline creation is in flight.
        unsafe { raw.destroy_pipeline_cache(self.cache, None) };
    }
}

/// Shader aliases for side-by-side benchmarks: `(from, to)` pairs.
static ALIASES: Mutex<Vec<(String, String)>> = Mutex::new(Vec::new());

/// Benchmark hook (`bench/examples/ab_kernels.rs`): from now on, kernels requested from
/// shader `from` are built from shader `to` instead (the same variant, constants and
/// subgroup size), in this process, until the next call; `&[]` clears. Graphs built
/// while an alias is set keep the kernels they got. This is how two versions of a
/// kernel are timed in one process, replay by replay, where timings of separate runs move
/// with the machine's state.
pub fn set_kernel_aliases(pairs: &[(&str, &str)]) {
    *ALIASES.lock().unwrap() = pairs.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect();
}

fn aliased(name: &str) -> String {
    ALIASES.lock().unwrap().iter().find(|(a, _)| a == name).map(|(_, b)| b.clone()).unwrap_or_else(|| name.to_string())
}

impl Device {
    /// The kernel for a shader variant with specialization constants given by name.
    /// Created once and cached on the device.
    pub fn kernel(&self, name: &str, variant: &str, spec: &[(&str, Spec)]) -> Result<Arc<Kernel>> {
        self.kernel_with(name, variant, spec, None)
    }

    /// As [`Device::kernel`], requiring a subgroup size (when the device can require one;
    /// otherwise the device's default subgroup size must equal it).
    pub fn kernel_with(&self, name: &str, variant: &str, spec: &[(&str, Spec)], subgroup: Option<u32>) -> Result<Arc<Kernel>> {
        let name = aliased(name);
        let name = name.as_str();
        let key: Key = (name.into(), variant.into(), spec.iter().map(|(k, v)| (k.to_string(), *v)).collect(), subgroup);
        if let Some(k) = self.kernels.kernels.lock().unwrap().get(&key) {
            return Ok(k.clone());
        }
        let shader = dstyle_glsl::find(name, variant).ok_or_else(|| EngineError::NoShader {
            name: name.into(),
            variant: variant.into(),
            known: dstyle_glsl::SHADERS
                .iter()
                .map(|s| if s.variant.is_empty() { s.name.to_string() } else { format!("{}@{}", s.name, s.variant) })
                .collect::<Vec<_>>()
                .join(", "),
        })?;
        let label = if variant.is_empty() { name.to_string() } else { format!("{name}@{variant}") };
        let words = shader.words();
        let refl = reflect(&label, &words)?;

        // Specialization by name.
        let mut entries = vec![];
        let mut data: Vec<u32> = vec![];
        let mut by_id = HashMap::new();
        for (sname, value) in spec {
            let info = refl.spec_constants.iter().find(|s| s.name == *sname).ok_or_else(|| EngineError::Reflect {
                shader: label.clone(),
                reason: format!(
                    "no specialization constant '{sname}'; it has {:?}",
                    refl.spec_constants.iter().map(|s| &s.name).collect::<Vec<_>>()
                ),
            })?;
            entries.push(vk::SpecializationMapEntry { constant_id: info.id, offset: (data.len() * 4) as u32, size: 4 });
            data.push(value.bits());
            by_id.insert(info.id, value.bits());
        }
        let workgroup_size = refl.workgroup_size(&by_id);
        let invocations: u32 = workgroup_size.iter().product();
        if invocations > self.info().max_workgroup_invocations {
            return Err(EngineError::Reflect {
                shader: label,
                reason: format!("workgroup {workgroup_size:?} exceeds the device's {} invocations", self.info().max_workgroup_invocations),
            });
        }
        let raw = &self.0.raw;
        let lb: Vec<_> = refl
            .bindings
            .iter()
            .map(|b| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(b.binding)
                    .descriptor_count(1)
                    .descriptor_type(if b.uniform { vk::DescriptorType::UNIFORM_BUFFER } else { vk::DescriptorType::STORAGE_BUFFER })
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        // SAFETY: valid create infos; objects are destroyed with the cache.
        unsafe {
            let set_layout = raw
                .create_descriptor_set_layout(&vk::DescriptorSetLayoutCreateInfo::default().bindings(&lb), None)
                .vk(|| format!("descriptor set layout of {label}"))?;
            let pcr = [vk::PushConstantRange { stage_flags: vk::ShaderStageFlags::COMPUTE, offset: 0, size: refl.push_constant_size }];
            let sl = [set_layout];
            let mut plci = vk::PipelineLayoutCreateInfo::default().set_layouts(&sl);
            if refl.push_constant_size > 0 {
                plci = plci.push_constant_ranges(&pcr);
            }
            let layout = raw.create_pipeline_layout(&plci, None).vk(|| format!("pipeline layout of {label}"))?;
            let module = raw
                .create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None)
                .vk(|| format!("shader module of {label}"))?;
            let spec_bytes: &[u8] = bytemuck::cast_slice(&data);
            let si = vk::SpecializationInfo::default().map_entries(&entries).data(spec_bytes);
            let mut req = vk::PipelineShaderStageRequiredSubgroupSizeCreateInfo::default();
            let mut stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::COMPUTE)
                .module(module)
                .name(c"main")
                .specialization_info(&si);
            if let Some(sg) = subgroup {
                let f = self.features();
                let (lo, hi) = self.info().subgroup_size_range;
                if f.subgroup_size_control && sg >= lo && sg <= hi {
                    req = req.required_subgroup_size(sg);
                    stage = stage.push_next(&mut req);
                    if f.compute_full_subgroups && workgroup_size[0] % sg == 0 {
                        stage = stage.flags(vk::PipelineShaderStageCreateFlags::REQUIRE_FULL_SUBGROUPS);
                    }
                } else if sg != self.info().subgroup_size {
                    raw.destroy_shader_module(module, None);
                    return Err(EngineError::MissingFeature {
                        device: self.info().name.clone(),
                        what: format!("subgroup size {sg} for {label}"),
                    });
                }
            }
            let ci = [vk::ComputePipelineCreateInfo::default().stage(stage).layout(layout)];
            let t0 = std::time::Instant::now();
            let res = raw.create_compute_pipelines(self.kernels.cache, &ci, None);
            if trace_pipelines() {
                let spec_txt: Vec<String> = spec.iter().map(|(k, v)| format!("{k}={}", v.bits())).collect();
                eprintln!(
                    "dstyle-vk pipeline {label} spec[{}] subgroup={} workgroup={workgroup_size:?} created in {:.1} ms",
                    spec_txt.join(","),
                    subgroup.map_or("default".to_string(), |s| s.to_string()),
                    t0.elapsed().as_secs_f64() * 1e3
                );
            }
            raw.destroy_shader_module(module, None);
            let pipeline = res.map_err(|(_, r)| EngineError::Vk { what: format!("creating pipeline {label}"), result: r })?[0];
            self.set_name(pipeline, &label);
            let k = Arc::new(Kernel {
                name: name.into(),
                variant: variant.into(),
                reflection: refl,
                workgroup_size,
                pipeline,
                layout,
                set_layout,
                spec: key.2.clone(),
                subgroup,
                code_words: words.len(),
                warmed: std::sync::atomic::AtomicBool::new(false),
            });
            self.kernels.kernels.lock().unwrap().insert(key, k.clone());
            Ok(k)
        }
    }

    /// Persists the pipeline cache now (it is also saved when the device is dropped).
    pub fn save_pipeline_cache(&self) {
        self.kernels.save(&self.0.raw);
    }
}
