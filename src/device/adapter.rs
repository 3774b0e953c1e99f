//! Adapter selection: a hardware adapter on any backend, else a software one (lavapipe),
//! overridable from the environment (`NTR_BACKEND`, `NTR_ADAPTER`, `NTR_SOFTWARE`) or the CLI.
use crate::error::{Error, Result};

/// How to choose the adapter. `Default` reads nothing; `from_env` reads the `NTR_*` variables.
#[derive(Clone, Debug, Default)]
pub struct DeviceOptions {
    /// Restrict to one backend: vulkan, metal, dx12, gl (None: all).
    pub backend: Option<String>,
    /// Pick the first adapter whose name contains this (case-insensitive).
    pub adapter: Option<String>,
    /// Only accept a software (CPU) adapter.
    pub force_software: bool,
    /// Do not print the chosen adapter.
    pub quiet: bool,
}

impl DeviceOptions {
    pub fn from_env() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        DeviceOptions {
            backend: var("NTR_BACKEND"),
            adapter: var("NTR_ADAPTER"),
            force_software: var("NTR_SOFTWARE").is_some_and(|v| v != "0"),
            quiet: var("NTR_QUIET").is_some_and(|v| v != "0"),
        }
    }
}

pub fn parse_backends(name: Option<&str>) -> Result<wgpu::Backends> {
    Ok(match name.map(|s| s.to_ascii_lowercase()).as_deref() {
        None | Some("all") => wgpu::Backends::all(),
        Some("vulkan") | Some("vk") => wgpu::Backends::VULKAN,
        Some("metal") => wgpu::Backends::METAL,
        Some("dx12") | Some("d3d12") => wgpu::Backends::DX12,
        Some("gl") | Some("opengl") | Some("gles") => wgpu::Backends::GL,
        Some(other) => {
            return Err(Error::Config(format!(
                "unknown backend {other:?}; use one of vulkan, metal, dx12, gl, all"
            )))
        }
    })
}

fn rank(info: &wgpu::AdapterInfo) -> u32 {
    use wgpu::DeviceType::*;
    let device = match info.device_type {
        DiscreteGpu => 0,
        IntegratedGpu => 1,
        VirtualGpu => 2,
        Other => 3,
        Cpu => 4,
    };
    // Prefer native APIs over GL for the same device class.
    let backend = match info.backend {
        wgpu::Backend::Gl => 1,
        _ => 0,
    };
    device * 2 + backend
}

/// The adapters `opts.backend` allows: native APIs first; GL only when asked for or when
/// nothing else exists (it is slower to start and its EGL probing is noisy on headless
/// machines).
pub fn enumerate_adapters(opts: &DeviceOptions) -> Result<Vec<wgpu::Adapter>> {
    let backends = parse_backends(opts.backend.as_deref())?;
    let enumerate = |b: wgpu::Backends| {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = b;
        let instance = wgpu::Instance::new(desc);
        pollster::block_on(instance.enumerate_adapters(b))
    };
    let mut adapters = Vec::new();
    if backends != wgpu::Backends::GL {
        if backends.contains(wgpu::Backends::VULKAN) {
            quiet_headless_vulkan();
        }
        adapters = enumerate(backends - wgpu::Backends::GL);
    }
    if adapters.is_empty() && backends.contains(wgpu::Backends::GL) {
        adapters = enumerate(wgpu::Backends::GL);
    }
    Ok(adapters)
}

/// Mesa's device-select Vulkan layer (implicit wherever Mesa's Vulkan drivers are installed)
/// looks for a Wayland compositor when an instance enables the Wayland surface extension, as
/// wgpu's instances do; without `XDG_RUNTIME_DIR` (CI, containers, training servers)
/// libwayland then prints `error: XDG_RUNTIME_DIR is invalid or not set in the environment.`
/// once per instance, though nothing failed. The layer only orders the devices (ntr ranks
/// them itself) or picks one the user named, so on such a machine it is turned off
/// (`NODEVICE_SELECT=1`, once, before the first Vulkan instance) unless the user set
/// `NODEVICE_SELECT`, `MESA_VK_DEVICE_SELECT`, `DRI_PRIME` or `WAYLAND_DISPLAY`. GL's EGL
/// probing prints the same line; GL is tried only when asked for or when nothing else exists.
fn quiet_headless_vulkan() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let set = |k: &str| std::env::var_os(k).is_some_and(|v| !v.is_empty());
        // libwayland's own test: a runtime directory is an absolute path
        let runtime_dir = std::env::var("XDG_RUNTIME_DIR").is_ok_and(|d| d.starts_with('/'));
        let chosen = [
            "NODEVICE_SELECT",
            "MESA_VK_DEVICE_SELECT",
            "DRI_PRIME",
            "WAYLAND_DISPLAY",
        ];
        if !runtime_dir && !chosen.iter().any(|k| set(k)) {
            std::env::set_var("NODEVICE_SELECT", "1");
        }
    });
}

/// Enumerate adapters and choose one according to `opts`.
pub fn choose_adapter(opts: &DeviceOptions) -> Result<wgpu::Adapter> {
    let adapters = enumerate_adapters(opts)?;
    let listing = adapters
        .iter()
        .map(|a| {
            let i = a.get_info();
            format!("  {} ({:?}, {:?})", i.name, i.backend, i.device_type)
        })
        .collect::<Vec<_>>()
        .join("\n");
    let mut candidates: Vec<wgpu::Adapter> = adapters
        .into_iter()
        .filter(|a| {
            let i = a.get_info();
            let name_ok = opts
                .adapter
                .as_ref()
                .is_none_or(|s| i.name.to_lowercase().contains(&s.to_lowercase()));
            let soft_ok = !opts.force_software || i.device_type == wgpu::DeviceType::Cpu;
            name_ok && soft_ok
        })
        .collect();
    candidates.sort_by_key(|a| rank(&a.get_info()));
    if let Some(a) = candidates.into_iter().next() {
        return Ok(a);
    }
    let asked = format!(
        "backend {}, adapter name {}, software only {}",
        opts.backend.as_deref().unwrap_or("any"),
        opts.adapter.as_deref().unwrap_or("any"),
        opts.force_software
    );
    Err(Error::NoAdapter(if listing.is_empty() {
        format!(
            "no adapter found ({asked}). On Debian/Ubuntu without a GPU install the software \
             Vulkan driver: `apt-get install -y mesa-vulkan-drivers libvulkan1`"
        )
    } else {
        format!("none of the adapters matches ({asked}); found:\n{listing}")
    }))
}
