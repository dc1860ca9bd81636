//! Engine errors. Every error names what it is about: the tensor, node, kernel or file.
use ash::vk;

/// Result alias of the engine.
pub type Result<T, E = EngineError> = std::result::Result<T, E>;

/// Everything that can go wrong in the engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The Vulkan loader could not be opened.
    #[error("the Vulkan loader (libvulkan.so.1) could not be loaded: {0}. Install it with `apt-get install libvulkan1 mesa-vulkan-drivers` (scripts/setup.sh does this)")]
    NoLoader(String),
    /// No usable Vulkan device.
    #[error("no usable Vulkan device{0}. For the CPU driver (lavapipe) install `mesa-vulkan-drivers` (Mesa 25 from bookworm-backports: scripts/setup.sh)")]
    NoDevice(String),
    /// `--device` / `DSTYLE_DEVICE` matched nothing.
    #[error("no Vulkan device matches '{selector}'; available: {available}")]
    DeviceNotFound { selector: String, available: String },
    /// A required device capability is missing.
    #[error("device '{device}' lacks {what}")]
    MissingFeature { device: String, what: String },
    /// A host's device (the embedding path) lacks what the engine needs, or the host's
    /// declaration of what it enabled does not hold.
    #[error("the host's device '{device}' cannot run the engine: {problems}. dstyle_engine::interop::requirements lists what to enable")]
    HostDevice { device: String, problems: String },
    /// The Khronos validation layer was requested but is not installed.
    #[error("the Khronos validation layer (VK_LAYER_KHRONOS_validation) is not installed: `apt-get install vulkan-validationlayers`")]
    NoValidationLayer,
    /// A Vulkan call failed.
    #[error("{what}: {result}")]
    Vk { what: String, result: vk::Result },
    /// Device memory allocation failed.
    #[error("allocating {bytes} bytes for '{name}': {reason}")]
    Alloc { name: String, bytes: u64, reason: String },
    /// A host wait ran out of time: the device is hung or the work is far longer than expected.
    #[error("timed out after {waited_ms} ms waiting for {what}")]
    Timeout { what: String, waited_ms: u64 },
    /// The device was lost while running a graph.
    #[error("device lost while running graph '{graph}'; last node that completed: {last_node}")]
    DeviceLost { graph: String, last_node: String },
    /// A shader is missing from the embedded set.
    #[error("shader '{name}' (variant '{variant}') is not embedded; known: {known}")]
    NoShader { name: String, variant: String, known: String },
    /// The SPIR-V of a shader could not be understood.
    #[error("reflecting shader '{shader}': {reason}")]
    Reflect { shader: String, reason: String },
    /// A node's bindings do not match its kernel.
    #[error("node '{node}' (kernel '{kernel}'): {reason}")]
    Binding { node: String, kernel: String, reason: String },
    /// A tensor's shape, size or dtype does not fit the operation.
    #[error("tensor '{tensor}': {reason}")]
    Tensor { tensor: String, reason: String },
    /// A configuration value (environment variable or option) is not valid.
    #[error("{option}: {reason}")]
    BadOption { option: String, reason: String },
    /// A graph could not be built.
    #[error("graph '{graph}': {reason}")]
    Graph { graph: String, reason: String },
}

pub(crate) trait VkResultExt<T> {
    fn vk(self, what: impl FnOnce() -> String) -> Result<T>;
}

impl<T> VkResultExt<T> for std::result::Result<T, vk::Result> {
    fn vk(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|result| EngineError::Vk { what: what(), result })
    }
}
