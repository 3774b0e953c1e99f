//! Bind groups cached by what they bind, so that a repeated training step creates none.
//!
//! A key holds clones of the wgpu handles it names (the layout, each buffer with its range,
//! each texture view), so the resources stay alive while their entry exists and no freed id
//! can come back naming other storage. The pool evicts the entries of a buffer or texture
//! before it frees one (`Gpu::release`, `Gpu::trim_pool`); the uniform parameters are
//! bound with a dynamic offset, so they do not make each dispatch's group unique.
use std::collections::{HashMap, HashSet};

#[derive(Clone, PartialEq, Eq, Hash)]
enum Bound {
    Buffer(wgpu::Buffer, u64, u64),
    Texture(wgpu::TextureView),
}

#[derive(PartialEq, Eq, Hash)]
struct Key {
    layout: wgpu::BindGroupLayout,
    bound: Vec<Bound>,
}

/// Most cached groups; past it the cache starts over (shapes that never repeat, such as
/// views at ever new offsets, would otherwise grow it while their buffers stay live).
const MAX_GROUPS: usize = 16384;

pub(crate) struct BindGroupCache {
    groups: HashMap<Key, wgpu::BindGroup>,
    /// Off: every dispatch creates its own group (`Gpu::set_bind_group_cache`).
    pub(crate) enabled: bool,
    pub(crate) created: u64,
    pub(crate) hits: u64,
}

impl Default for BindGroupCache {
    fn default() -> Self {
        BindGroupCache {
            groups: HashMap::new(),
            enabled: true,
            created: 0,
            hits: 0,
        }
    }
}

impl BindGroupCache {
    /// The group binding `params` (the uniform arena, at a dynamic offset) at binding 0 and
    /// `resources` at 1.., made once per distinct (layout, resources).
    pub(crate) fn get(
        &mut self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        params: &wgpu::Buffer,
        resources: &[super::Resource],
    ) -> wgpu::BindGroup {
        let bound: Vec<Bound> = resources
            .iter()
            .map(|r| match r {
                super::Resource::Buffer(b) => Bound::Buffer(b.buffer.clone(), b.offset, b.size),
                super::Resource::Texture(v) => Bound::Texture((*v).clone()),
            })
            .collect();
        let key = Key {
            layout: layout.clone(),
            bound,
        };
        if self.enabled {
            if let Some(bg) = self.groups.get(&key) {
                self.hits += 1;
                return bg.clone();
            }
        }
        // from the resources themselves, not the key: with the cache off this is the plain
        // per-dispatch path that tests compare the cache against
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: params,
                offset: 0,
                size: wgpu::BufferSize::new(super::kernel::PARAM_BYTES),
            }),
        }];
        for (i, r) in resources.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: match r {
                    super::Resource::Buffer(b) => {
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: b.buffer,
                            offset: b.offset,
                            size: wgpu::BufferSize::new(b.size),
                        })
                    }
                    super::Resource::Texture(v) => wgpu::BindingResource::TextureView(v),
                },
            });
        }
        let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout,
            entries: &entries,
        });
        self.created += 1;
        if self.enabled {
            if self.groups.len() >= MAX_GROUPS {
                self.groups.clear();
            }
            self.groups.insert(key, bg.clone());
        }
        bg
    }

    /// Drop every group that binds one of `buffers` or `views` (they are about to be freed).
    // wgpu handles hash and compare by their id, which their interior mutability never changes
    #[allow(clippy::mutable_key_type)]
    pub(crate) fn evict(&mut self, buffers: &[wgpu::Buffer], views: &[&wgpu::TextureView]) {
        if self.groups.is_empty() || (buffers.is_empty() && views.is_empty()) {
            return;
        }
        let buffers: HashSet<&wgpu::Buffer> = buffers.iter().collect();
        let views: HashSet<&wgpu::TextureView> = views.iter().copied().collect();
        self.groups.retain(|k, _| {
            !k.bound.iter().any(|b| match b {
                Bound::Buffer(buf, ..) => buffers.contains(buf),
                Bound::Texture(v) => views.contains(v),
            })
        });
    }

    pub(crate) fn clear(&mut self) {
        self.groups.clear();
    }

    pub(crate) fn len(&self) -> usize {
        self.groups.len()
    }
}
