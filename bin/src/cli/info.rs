//! `dstyle-vk info`.
use super::Global;
use dstyle_vk::engine::{enumerate_devices, format_uuid, tier, vk, KernelTier};
use dstyle_vk::stylize::Precision;

/// Options of `info`.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {}

fn mib(b: u64) -> String {
    format!("{:.0} MiB", b as f64 / (1u64 << 20) as f64)
}

pub fn info(g: &Global, _a: &InfoArgs) -> anyhow::Result<()> {
    let devices = enumerate_devices()?;
    if devices.is_empty() {
        anyhow::bail!("no Vulkan 1.3 device with timeline semaphores and synchronization2 (install mesa-vulkan-drivers from bookworm-backports for lavapipe: scripts/setup.sh)");
    }
    for a in &devices {
        let i = &a.info;
        let f = &a.features;
        println!("device {}: {} ({:?})", a.index, i.name, i.device_type);
        println!("  driver                 {}", i.driver);
        println!("  uuid                   {}  (--device uuid:…)", format_uuid(&i.device_uuid));
        match i.pci {
            Some(p) => println!("  pci                    {p}  (--device pci:…)"),
            None => println!("  pci                    none (no VK_EXT_pci_bus_info)"),
        }
        println!(
            "  api                    {}.{}.{}",
            vk::api_version_major(i.api_version),
            vk::api_version_minor(i.api_version),
            vk::api_version_patch(i.api_version)
        );
        println!("  subgroup size          {} (range {}..{})", i.subgroup_size, i.subgroup_size_range.0, i.subgroup_size_range.1);
        if i.device_type == vk::PhysicalDeviceType::CPU {
            println!("  llvmpipe SIMD width    {}", dstyle_vk::engine::cpu::choose_vector_width());
            let warmup = if dstyle_vk::engine::warmup::on_for_cpu_devices() {
                format!("on: kernels compile at graph build, {} at once", dstyle_vk::engine::warmup::threads())
            } else {
                "off: kernels compile at their first dispatch".to_string()
            };
            println!("  kernel warm-up         {warmup} (DSTYLE_WARMUP=on|off, DSTYLE_WARMUP_THREADS=n)");
        }
        println!("  max storage range      {}", mib(i.max_storage_buffer_range));
        println!("  max allocation         {}", mib(i.max_allocation_size));
        println!("  device-local heap      {}", mib(i.device_local_heap));
        match a.memory_free_now {
            Some(b) => println!("  free now               {} (VK_EXT_memory_budget)", mib(b)),
            None => println!("  free now               unknown (no VK_EXT_memory_budget: the pre-check uses the heap size)"),
        }
        println!("  shared memory          {} KiB", i.max_shared_memory / 1024);
        println!("  workgroup invocations  {}", i.max_workgroup_invocations);
        println!("  workgroup count        {:?}", i.max_workgroup_count);
        println!("  push constants         {} bytes", i.max_push_constants);
        println!("  timestamp period       {} ns", i.timestamp_period_ns);
        let yn = |b: bool| if b { "yes" } else { "no" };
        println!(
            "  features               f16 storage {}, f16 math {}, int64 {}, f32 atomic add {}, device address {}, subgroup size control {}, timestamps {}, external memory fd {}, external semaphore fd {}",
            yn(f.storage_f16),
            yn(f.shader_f16),
            yn(f.shader_int64),
            yn(f.atomic_float_add),
            yn(f.buffer_device_address),
            yn(f.subgroup_size_control),
            yn(f.timestamps),
            yn(f.external_memory_fd),
            yn(f.external_semaphore_fd)
        );
        println!(
            "  cooperative matrix     {}",
            if f.cooperative_matrix { format!("yes, {} shape(s)", i.coopmat_shapes.len()) } else { "no".into() }
        );
        for s in &i.coopmat_shapes {
            let used = if i.coopmat_shape == Some(*s) { "  (used by the coopmat kernels)" } else { "" };
            println!("    {s}{used}");
        }
        // What the device would run: an override (DSTYLE_KERNELS, --kernels) applies when
        // the device is opened, so it is shown here as well.
        let default = tier::default_tier(i, f);
        let chosen = match (g.kernels, std::env::var(tier::KERNELS_ENV)) {
            (Some(t), _) => t,
            (None, Ok(v)) if !v.trim().is_empty() => v.parse::<KernelTier>()?,
            _ => default,
        };
        let tiers: Vec<String> = tier::supported_tiers(i, f)
            .iter()
            .map(|t| match (*t, tier::coopmat_native(i, f)) {
                (KernelTier::Coopmat, false) => format!("{t} (emulated)"),
                _ => t.to_string(),
            })
            .collect();
        println!("  kernel tiers           {} (default {default}; in use {chosen})", tiers.join(", "));
        let precisions = if f.storage_f16 && f.shader_f16 { "f32, f16" } else { "f32" };
        println!("  precision              {precisions} (default {}; run/probe --precision)", Precision::default_for_adapter(i, f));
    }
    Ok(())
}
