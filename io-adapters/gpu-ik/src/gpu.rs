//! The wgpu backend: device, pipelines and buffers created once (for a
//! maximum batch size) and reused by every batch. Not real-time: creation
//! takes up to seconds (adapter discovery, shader compilation); each batch
//! blocks on the GPU (upload, two dispatches, readback).

use super::{
    check_batch, pack_model, pack_primitive, params, BatchAnswer, BatchIkConfig, Capacity, CpuIk, GpuIkError,
    PackedBest, PackedConfig, PackedModel, PackedObstacle, PackedSeedResult, PackedTarget, Params, PreparedBatch,
    SHADER_WGSL, WORKGROUP_SIZE,
};
use rt_core::geometry::Primitive;
use rt_core::math::{Mat3, Vec3};
use rt_core::model::RobotModel;
use rt_core::obstacles::MAX_OBSTACLES;
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

/// The batched solver on a wgpu device (any backend wgpu finds: a real GPU,
/// or a software adapter such as Mesa's lavapipe).
pub struct GpuIk {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    init_pipeline: wgpu::ComputePipeline,
    solve_pipeline: wgpu::ComputePipeline,
    choose_pipeline: wgpu::ComputePipeline,
    probe_pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    params_buf: wgpu::Buffer,
    targets_buf: wgpu::Buffer,
    seeds_buf: wgpu::Buffer,
    refs_buf: wgpu::Buffer,
    results_buf: wgpu::Buffer,
    best_buf: wgpu::Buffer,
    obstacles_buf: wgpu::Buffer,
    readback_buf: wgpu::Buffer,
    cfg: BatchIkConfig,
    capacity: Capacity,
    dof: usize,
    n_spheres: usize,
    packed_model: PackedModel,
    /// Set by the device-lost callback: why the device was lost.
    lost: Arc<Mutex<Option<String>>>,
    /// Created by `BatchIk::new` with `Auto`: a GPU failure falls back to the CPU.
    pub(crate) auto_fallback: bool,
}

fn size_of_n<T>(n: usize) -> u64 {
    (size_of::<T>() * n.max(1)) as u64
}

fn request_adapter(instance: &wgpu::Instance) -> Result<wgpu::Adapter, GpuIkError> {
    let first = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }));
    match first {
        Ok(a) => Ok(a),
        Err(e1) => pollster::block_on(
            instance
                .request_adapter(&wgpu::RequestAdapterOptions { force_fallback_adapter: true, ..Default::default() }),
        )
        .map_err(|e2| {
            GpuIkError::NoAdapter(format!(
                "{e1}; no fallback (software) adapter either: {e2} (on Linux, install mesa-vulkan-drivers for lavapipe)"
            ))
        }),
    }
}

impl GpuIk {
    /// Find an adapter (a hardware one first, then a fallback/software one),
    /// create the device, compile the shader (validated by naga) and allocate
    /// every buffer for `capacity`. Blocking; allocates.
    pub fn new(model: &RobotModel, cfg: BatchIkConfig, capacity: Capacity) -> Result<Self, GpuIkError> {
        cfg.validate()?;
        capacity.validate()?;
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = request_adapter(&instance)?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let slots = capacity.max_problems * capacity.max_seeds;
        let largest = size_of_n::<PackedSeedResult>(slots).max(size_of_n::<PackedConfig>(slots));
        if largest > limits.max_storage_buffer_binding_size || largest > limits.max_buffer_size {
            return Err(GpuIkError::BadConfig(format!(
                "capacity: {} x {} slots need a {largest}-byte storage buffer; adapter '{}' allows {}",
                capacity.max_problems, capacity.max_seeds, info.name, limits.max_storage_buffer_binding_size
            )));
        }
        if limits.max_storage_buffers_per_shader_stage < 7 {
            return Err(GpuIkError::NoAdapter(format!(
                "adapter '{}' allows {} storage buffers per stage, the shader needs 7",
                info.name, limits.max_storage_buffers_per_shader_stage
            )));
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("gpu-ik"),
            required_features: wgpu::Features::empty(),
            required_limits: limits,
            ..Default::default()
        }))
        .map_err(|e| GpuIkError::NoAdapter(format!("adapter '{}': cannot create a device: {e}", info.name)))?;
        let lost = Arc::new(Mutex::new(None));
        let lost_cb = Arc::clone(&lost);
        device.set_device_lost_callback(move |reason, message| {
            if let Ok(mut l) = lost_cb.lock() {
                *l = Some(format!("device lost ({reason:?}): {message}"));
            }
        });

        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("gpu-ik shader"),
            source: wgpu::ShaderSource::Wgsl(SHADER_WGSL.into()),
        });
        let entry = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        };
        let ro = wgpu::BufferBindingType::Storage { read_only: true };
        let rw = wgpu::BufferBindingType::Storage { read_only: false };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("gpu-ik bindings"),
            entries: &[
                entry(0, wgpu::BufferBindingType::Uniform),
                entry(1, ro),
                entry(2, ro),
                entry(3, ro),
                entry(4, ro),
                entry(5, rw),
                entry(6, rw),
                entry(7, ro),
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("gpu-ik layout"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = |entry_point: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry_point),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some(entry_point),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let init_pipeline = pipeline("init");
        let solve_pipeline = pipeline("solve");
        let choose_pipeline = pipeline("choose");
        let probe_pipeline = pipeline("probe_distance");

        let storage = |label: &str, size: u64, extra: wgpu::BufferUsages| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage: wgpu::BufferUsages::STORAGE | extra,
                mapped_at_creation: false,
            })
        };
        let packed_model: PackedModel = pack_model(model, &cfg);
        let model_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("gpu-ik model"),
            contents: bytemuck::bytes_of(&packed_model),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let params_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu-ik params"),
            size: size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dst = wgpu::BufferUsages::COPY_DST;
        let targets_buf = storage("gpu-ik targets", size_of_n::<PackedTarget>(capacity.max_problems), dst);
        let seeds_buf = storage("gpu-ik seeds", size_of_n::<PackedConfig>(slots), dst);
        let refs_buf = storage("gpu-ik references", size_of_n::<PackedConfig>(capacity.max_problems), dst);
        let results_buf =
            storage("gpu-ik seed results", size_of_n::<PackedSeedResult>(slots), wgpu::BufferUsages::COPY_SRC);
        let obstacles_buf = storage("gpu-ik obstacles", size_of_n::<PackedObstacle>(MAX_OBSTACLES), dst);
        let best_size = size_of_n::<PackedBest>(capacity.max_problems);
        let best_buf = storage("gpu-ik best", best_size, wgpu::BufferUsages::COPY_SRC);
        let readback_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu-ik readback"),
            size: best_size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("gpu-ik bind group"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: params_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: model_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: targets_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 3, resource: seeds_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 4, resource: refs_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 5, resource: results_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 6, resource: best_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 7, resource: obstacles_buf.as_entire_binding() },
            ],
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuIkError::Device(format!("shader or pipeline creation failed on '{}': {e}", info.name)));
        }
        Ok(Self {
            device,
            queue,
            info,
            init_pipeline,
            solve_pipeline,
            choose_pipeline,
            probe_pipeline,
            bind_group,
            params_buf,
            targets_buf,
            seeds_buf,
            refs_buf,
            results_buf,
            best_buf,
            obstacles_buf,
            readback_buf,
            cfg,
            capacity,
            dof: model.dof(),
            n_spheres: model.spheres().len(),
            packed_model,
            lost,
            auto_fallback: false,
        })
    }

    /// The CPU fallback for this solver's model, configuration and capacity,
    /// remembering `reason`. Not real-time (allocates).
    pub(crate) fn cpu_fallback(&self, reason: String) -> Result<CpuIk, GpuIkError> {
        let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let mut c = CpuIk::from_packed(self.packed_model, self.dof, self.n_spheres, self.cfg, self.capacity, threads);
        c.fallback_reason = Some(reason);
        Ok(c)
    }

    /// Test hook: destroys the wgpu device (`wgpu::Device::destroy`), as a
    /// driver reset would; every later batch on this solver fails with
    /// [`GpuIkError::Device`] (and `auto` falls back to the CPU).
    #[doc(hidden)]
    pub fn force_device_loss(&self) {
        self.device.destroy();
    }

    fn check_lost(&self) -> Result<(), GpuIkError> {
        match self.lost.lock().ok().and_then(|l| l.clone()) {
            Some(m) => Err(GpuIkError::Device(m)),
            None => Ok(()),
        }
    }

    /// Test hook: the shader's `sphere_distance` for every (query sphere,
    /// primitive) pair, query-major: `(signed distance, unit gradient)` in
    /// `f32`. At most 64 primitives and `capacity.max_problems` queries.
    /// Blocks; allocates a readback buffer per call.
    #[doc(hidden)]
    pub fn probe_distances(
        &mut self,
        queries: &[(Vec3, f64)],
        primitives: &[Primitive],
    ) -> Result<Vec<(f32, [f32; 3])>, GpuIkError> {
        self.check_lost()?;
        let (n, s) = (queries.len(), primitives.len());
        if n == 0 || n > self.capacity.max_problems || s == 0 || s > MAX_OBSTACLES.min(self.capacity.max_seeds) {
            return Err(GpuIkError::BadConfig(format!(
                "probe_distances: {n} queries x {s} primitives exceed the capacity or are empty"
            )));
        }
        let prm = params(&self.cfg, n, s, self.dof, 0, s);
        let targets: Vec<PackedTarget> = queries
            .iter()
            .map(|(c, r)| {
                let (cols, _) = super::pack_transform(&rt_core::math::Transform::new(Mat3::identity(), *c));
                PackedTarget { c: cols, pos: [c.x as f32, c.y as f32, c.z as f32, *r as f32] }
            })
            .collect();
        let obstacles: Vec<PackedObstacle> = primitives.iter().map(pack_primitive).collect();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        self.queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&prm));
        self.queue.write_buffer(&self.targets_buf, 0, bytemuck::cast_slice(&targets));
        self.queue.write_buffer(&self.obstacles_buf, 0, bytemuck::cast_slice(&obstacles));
        let bytes = size_of_n::<PackedSeedResult>(n * s);
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu-ik probe readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("probe") });
        {
            let mut pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("probe"), timestamp_writes: None });
            pass.set_pipeline(&self.probe_pipeline);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.dispatch_workgroups(((n * s) as u32).div_ceil(WORKGROUP_SIZE), 1, 1);
        }
        enc.copy_buffer_to_buffer(&self.results_buf, 0, &readback, 0, bytes);
        self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuIkError::Device(format!("probe submission failed: {e}")));
        }
        let raw: Vec<PackedSeedResult> = self.read_back(&readback, bytes)?;
        Ok(raw.iter().map(|r| (r.err[0], [r.err[1], r.err[2], r.err[3]])).collect())
    }

    /// Every seed's outcome, problem-major, as [`CpuIk::solve_seeds`] (solves
    /// the batch, then reads the per-seed results back through a readback
    /// buffer allocated per call). Blocks; allocates.
    pub fn solve_seeds(&mut self, batch: &PreparedBatch) -> Result<Vec<super::SeedOutcome>, GpuIkError> {
        self.solve(batch)?;
        let bytes = size_of_n::<PackedSeedResult>(batch.n_problems * batch.n_seeds);
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu-ik seed readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("seeds") });
        enc.copy_buffer_to_buffer(&self.results_buf, 0, &readback, 0, bytes);
        self.queue.submit([enc.finish()]);
        let raw: Vec<PackedSeedResult> = self.read_back(&readback, bytes)?;
        Ok(raw.iter().map(super::SeedOutcome::from_packed).collect())
    }

    /// Map `buf[..bytes]`, copy it out, unmap. Any failure (including a lost
    /// device) is [`GpuIkError::Device`].
    fn read_back<T: bytemuck::Pod>(&self, buf: &wgpu::Buffer, bytes: u64) -> Result<Vec<T>, GpuIkError> {
        let slice = buf.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuIkError::Device(format!("waiting for the batch: {e}")))?;
        self.check_lost()?;
        rx.recv()
            .map_err(|e| GpuIkError::Device(format!("readback callback lost: {e}")))?
            .map_err(|e| GpuIkError::Device(format!("mapping the readback buffer: {e}")))?;
        let out = {
            let view = slice.get_mapped_range().map_err(|e| GpuIkError::Device(format!("readback view: {e}")))?;
            bytemuck::pod_collect_to_vec(&view)
        };
        buf.unmap();
        Ok(out)
    }

    /// The adapter's name, driver, backend and device type.
    pub fn adapter_description(&self) -> String {
        let i = &self.info;
        format!("{} ({} {}, {:?}, {:?})", i.name, i.driver, i.driver_info, i.backend, i.device_type).replace("  ", " ")
    }

    /// The adapter's information as wgpu reports it.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// The capacity the buffers were allocated for.
    pub fn capacity(&self) -> Capacity {
        self.capacity
    }

    /// Solve a batch: upload targets, seeds, references and obstacles into
    /// the pre-allocated buffers, dispatch `init` and then `solve` (one
    /// invocation per (problem, seed), a bounded number of iterations per
    /// dispatch, repeated until every seed is done) and `choose` (one per
    /// problem), read the chosen answers back.
    /// Blocks until the GPU is done; allocates only the result vector.
    pub fn solve(&mut self, batch: &PreparedBatch) -> Result<Vec<BatchAnswer>, GpuIkError> {
        check_batch(batch, self.capacity, self.dof, self.n_spheres)?;
        self.check_lost()?;
        let (n, s) = (batch.n_problems, batch.n_seeds);
        let prm = params(&self.cfg, n, s, self.dof, self.n_spheres, batch.n_obstacles);
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        self.queue.write_buffer(&self.obstacles_buf, 0, bytemuck::cast_slice(&batch.obstacles));
        self.queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&prm));
        self.queue.write_buffer(&self.targets_buf, 0, bytemuck::cast_slice(&batch.targets));
        self.queue.write_buffer(&self.seeds_buf, 0, bytemuck::cast_slice(&batch.seeds));
        self.queue.write_buffer(&self.refs_buf, 0, bytemuck::cast_slice(&batch.refs));
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("gpu-ik") });
        {
            let mut pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("gpu-ik"), timestamp_writes: None });
            let groups = ((n * s) as u32).div_ceil(WORKGROUP_SIZE);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.set_pipeline(&self.init_pipeline);
            pass.dispatch_workgroups(groups, 1, 1);
            // `solve` runs `prm.chunk` iterations per dispatch; one more
            // dispatch gives every seed its final convergence check.
            pass.set_pipeline(&self.solve_pipeline);
            for _ in 0..self.cfg.max_iterations.div_ceil(prm.chunk) + 1 {
                pass.dispatch_workgroups(groups, 1, 1);
            }
            pass.set_pipeline(&self.choose_pipeline);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.dispatch_workgroups((n as u32).div_ceil(WORKGROUP_SIZE), 1, 1);
        }
        let bytes = size_of_n::<PackedBest>(n);
        enc.copy_buffer_to_buffer(&self.best_buf, 0, &self.readback_buf, 0, bytes);
        self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuIkError::Device(format!("batch submission failed: {e}")));
        }
        let best: Vec<PackedBest> = self.read_back(&self.readback_buf, bytes)?;
        let answers = best.iter().map(|b| BatchAnswer::from_packed(b, self.dof)).collect();
        Ok(answers)
    }
}
