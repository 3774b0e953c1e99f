//! Zero-copy operand textures on lavapipe (Vulkan). There a kernel reads its
//! operands through flat rgba32float textures (`Gpu::buffer_to_texture`), and a copy into
//! one is a memcpy on the queue's one thread while the other core waits: ~650 MB and ~85 ms
//! of a small-preset training step. Here instead each pool buffer owns its `VkDeviceMemory`,
//! and the texture of a buffer range is a linear image bound to that memory at the range's
//! offset: the same bytes, read in place, never stale, never copied. lavapipe lays a linear
//! 1024-texel rgba32float image out as rows of exactly 16 KiB (checked at start, with the
//! alignments; anything else turns this off) and runs each dispatch to its end before the
//! next, so wgpu not knowing that the two alias needs no barrier. A dispatch that writes a
//! range it also reads through an alias gets a copy for that read (`Gpu::unalias`).
use super::pool::{PooledTexture, FLAT_TEXELS};
use ash::vk;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use wgpu::hal::api::Vulkan;

/// Bytes of one flat texture row.
const ROW_BYTES: u64 = FLAT_TEXELS as u64 * 16;

/// A buffer's memory and its `VkBuffer`, freed when the buffer and every alias are gone.
struct Memory {
    device: ash::Device,
    memory: vk::DeviceMemory,
    buffer: vk::Buffer,
    size: u64,
}

impl Drop for Memory {
    fn drop(&mut self) {
        // SAFETY: wgpu has destroyed the buffer and every image bound to this memory (each
        // holds an Arc to it until its drop callback runs).
        unsafe {
            self.device.destroy_buffer(self.buffer, None);
            self.device.free_memory(self.memory, None);
        }
    }
}

struct Aliased {
    memory: Arc<Memory>,
    /// (byte offset, floats) -> the image over that range.
    textures: Vec<(u64, usize, PooledTexture)>,
}

pub(crate) struct Aliaser {
    /// Whether reads go through aliases now (`Gpu::set_alias_textures`).
    pub(crate) enabled: std::sync::atomic::AtomicBool,
    device: ash::Device,
    memory_type: u32,
    max_rows: u32,
    by_buffer: Mutex<HashMap<wgpu::Buffer, Aliased>>,
}

/// A linear 1024 x `rows` rgba32float storage image, unbound.
fn create_image(device: &ash::Device, rows: u32) -> Option<vk::Image> {
    let info = vk::ImageCreateInfo::default()
        .image_type(vk::ImageType::TYPE_2D)
        .format(vk::Format::R32G32B32A32_SFLOAT)
        .extent(vk::Extent3D {
            width: FLAT_TEXELS,
            height: rows,
            depth: 1,
        })
        .mip_levels(1)
        .array_layers(1)
        .samples(vk::SampleCountFlags::TYPE_1)
        .tiling(vk::ImageTiling::LINEAR)
        .usage(vk::ImageUsageFlags::STORAGE)
        .initial_layout(vk::ImageLayout::UNDEFINED);
    // SAFETY: a valid create info on a live device.
    unsafe { device.create_image(&info, None) }.ok()
}

impl Aliaser {
    /// An aliaser for `device` when it is Vulkan and a linear image of flat rows is laid out
    /// as the buffers are (row pitch 16 KiB, no offset, one memory type for both, 16-byte
    /// alignment); else None.
    pub(crate) fn probe(device: &wgpu::Device, limits: &wgpu::Limits) -> Option<Aliaser> {
        // SAFETY: only handles are taken; the device outlives the aliaser (both live in Gpu).
        let hal = unsafe { device.as_hal::<Vulkan>() }?;
        let raw = hal.raw_device().clone();
        let instance = hal.shared_instance().raw_instance();
        // SAFETY: a query on the live physical device.
        let props =
            unsafe { instance.get_physical_device_memory_properties(hal.raw_physical_device()) };
        let image = create_image(&raw, 4)?;
        // SAFETY: queries on the image just created, then its destruction.
        let (req, layout) = unsafe {
            let req = raw.get_image_memory_requirements(image);
            let layout = raw.get_image_subresource_layout(
                image,
                vk::ImageSubresource {
                    aspect_mask: vk::ImageAspectFlags::COLOR,
                    mip_level: 0,
                    array_layer: 0,
                },
            );
            raw.destroy_image(image, None);
            (req, layout)
        };
        let flat = layout.offset == 0
            && layout.row_pitch == ROW_BYTES
            && 16u64.is_multiple_of(req.alignment);
        let host = vk::MemoryPropertyFlags::HOST_VISIBLE;
        let memory_type = (0..props.memory_type_count).find(|&i| {
            req.memory_type_bits & (1 << i) != 0
                && props.memory_types[i as usize].property_flags.contains(host)
        })?;
        flat.then(|| Aliaser {
            enabled: std::sync::atomic::AtomicBool::new(true),
            device: raw,
            memory_type,
            max_rows: limits.max_texture_dimension_2d,
            by_buffer: Mutex::new(HashMap::new()),
        })
    }

    /// A storage buffer of `bytes` on memory of its own, with room after it for the
    /// power-of-two heights of its aliases; None when Vulkan refuses (the caller then makes
    /// an ordinary buffer).
    pub(crate) fn create_buffer(
        &self,
        device: &wgpu::Device,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> Option<wgpu::Buffer> {
        let d = &self.device;
        let info = vk::BufferCreateInfo::default().size(bytes).usage(
            vk::BufferUsageFlags::STORAGE_BUFFER
                | vk::BufferUsageFlags::TRANSFER_SRC
                | vk::BufferUsageFlags::TRANSFER_DST,
        );
        // SAFETY: valid create and allocate infos on a live device; every handle made here
        // is destroyed on each failure path or handed to `Memory`.
        let memory = unsafe {
            let buffer = d.create_buffer(&info, None).ok()?;
            let req = d.get_buffer_memory_requirements(buffer);
            // an alias of the last range may reach up to twice its size in whole rows, and
            // llvmpipe sizes images in blocks of 4 rows
            let size = 2 * bytes + 8 * ROW_BYTES;
            let alloc = vk::MemoryAllocateInfo::default()
                .allocation_size(size)
                .memory_type_index(self.memory_type);
            let memory = match req.memory_type_bits & (1 << self.memory_type) != 0 {
                true => d.allocate_memory(&alloc, None).ok(),
                false => None,
            };
            let Some(memory) = memory else {
                d.destroy_buffer(buffer, None);
                return None;
            };
            if d.bind_buffer_memory(buffer, memory, 0).is_err() {
                d.destroy_buffer(buffer, None);
                d.free_memory(memory, None);
                return None;
            }
            Arc::new(Memory {
                device: d.clone(),
                memory,
                buffer,
                size,
            })
        };
        let keep = memory.clone();
        // SAFETY: the buffer is bound to memory that lives until the drop callback runs.
        let wb = unsafe {
            let hal = wgpu::hal::vulkan::Buffer::from_raw_externally_owned(
                memory.buffer,
                Box::new(move || drop(keep)),
            );
            device.create_buffer_from_hal::<Vulkan>(
                hal,
                &wgpu::BufferDescriptor {
                    label: Some("ntr.tensor"),
                    size: bytes,
                    usage,
                    mapped_at_creation: false,
                },
            )
        };
        self.by_buffer.lock().unwrap().insert(
            wb.clone(),
            Aliased {
                memory,
                textures: Vec::new(),
            },
        );
        Some(wb)
    }

    /// The texture over the first `floats` floats at `offset` of an aliased buffer, made on
    /// first use and kept with the buffer; None for other buffers and ranges that do not fit.
    pub(crate) fn texture(
        &self,
        device: &wgpu::Device,
        buffer: &wgpu::Buffer,
        offset: u64,
        floats: usize,
    ) -> Option<PooledTexture> {
        if !self.enabled.load(std::sync::atomic::Ordering::Relaxed) {
            return None;
        }
        let mut map = self.by_buffer.lock().unwrap();
        let entry = map.get_mut(buffer)?;
        if let Some(t) = entry
            .textures
            .iter()
            .find(|t| t.0 == offset && t.1 == floats)
        {
            return Some(t.2.clone());
        }
        // power-of-two heights, as the copies (llvmpipe compiles a variant per such flag)
        let rows = (floats as u64 / 4)
            .div_ceil(FLAT_TEXELS as u64)
            .next_power_of_two();
        let mem = &entry.memory;
        if !offset.is_multiple_of(16)
            || rows > self.max_rows as u64
            || offset + rows * ROW_BYTES > mem.size
        {
            return None;
        }
        let d = &self.device;
        let image = create_image(d, rows as u32)?;
        // SAFETY: the image is bound inside the live memory (checked above) or destroyed.
        unsafe {
            let req = d.get_image_memory_requirements(image);
            if !offset.is_multiple_of(req.alignment)
                || offset + req.size > mem.size
                || d.bind_image_memory(image, mem.memory, offset).is_err()
            {
                d.destroy_image(image, None);
                return None;
            }
        }
        let size = wgpu::Extent3d {
            width: FLAT_TEXELS,
            height: rows as u32,
            depth_or_array_layers: 1,
        };
        let (dev, keep) = (d.clone(), mem.clone());
        let drop_image = Box::new(move || {
            // SAFETY: wgpu is done with the image when it runs its drop callback.
            unsafe { dev.destroy_image(image, None) };
            drop(keep);
        });
        let desc = wgpu::TextureDescriptor {
            label: Some("ntr.alias"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::STORAGE_BINDING,
            view_formats: &[],
        };
        // SAFETY: `image` was created by this device with this descriptor and is bound.
        let tex = unsafe {
            let hal_device = device.as_hal::<Vulkan>()?;
            let hal = hal_device.texture_from_raw(
                image,
                &wgpu::hal::TextureDescriptor {
                    label: desc.label,
                    size,
                    mip_level_count: desc.mip_level_count,
                    sample_count: desc.sample_count,
                    dimension: desc.dimension,
                    format: desc.format,
                    usage: wgpu::TextureUses::STORAGE_READ_ONLY,
                    memory_flags: wgpu::hal::MemoryFlags::empty(),
                    view_formats: vec![],
                },
                Some(drop_image),
                wgpu::hal::vulkan::TextureMemory::External,
            );
            drop(hal_device);
            device.create_texture_from_hal::<Vulkan>(hal, &desc, wgpu::TextureUses::UNINITIALIZED)
        };
        let view = tex.create_view(&Default::default());
        let t = PooledTexture::unpooled(tex, view);
        entry.textures.push((offset, floats, t.clone()));
        Some(t)
    }

    /// The byte ranges of `buffer` read through aliases now, with their views.
    pub(crate) fn aliases_of(&self, buffer: &wgpu::Buffer) -> Vec<(u64, u64, PooledTexture)> {
        let map = self.by_buffer.lock().unwrap();
        map.get(buffer).map_or_else(Vec::new, |e| {
            e.textures
                .iter()
                .map(|t| (t.0, 4 * t.1 as u64, t.2.clone()))
                .collect()
        })
    }

    /// Forget `buffers` (the pool freed them): their aliases and memory go with them.
    pub(crate) fn forget(&self, buffers: &[wgpu::Buffer]) -> Vec<PooledTexture> {
        let mut map = self.by_buffer.lock().unwrap();
        buffers
            .iter()
            .filter_map(|b| map.remove(b))
            .flat_map(|e| e.textures.into_iter().map(|t| t.2))
            .collect()
    }
}
