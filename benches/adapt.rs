//! Model adaptation time per frame, like thesis Table 4.2 (32 s DM + 80 s EOM a frame on an SGI
//! O2): the coarse pass (DM) and the fine pass (EOM) on the CPU references and on the GPU
//! kernels (lavapipe here; a real adapter with FACECALL_BENCH_HARDWARE=1), on a rendered
//! ~200 px face with every expression of the synthetic sequence at half strength:
//! `cargo bench --bench adapt`. Compare columns of one run; absolute times drift here.

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::dispatch::GpuKernels;
use facecall::gpu::Kernels;
use facecall::model::adapt::{colour_sets, eom, Adapter, EomOrder, Prepared, Targets};
use facecall::model::synth::{deform, luma, Expression};
use facecall::render::{rasterize, MeshDraw};
use glam::{Vec2, Vec3};
use std::sync::Arc;

fn adapt(c: &mut Criterion) {
    let (model, pose, background) = common::textured_generic();
    let e = Expression {
        eyes_closed: 0.5,
        brows_up: 0.5,
        smile: 0.5,
        mouth_open: 0.5,
    };
    let truth: Vec<Vec3> = deform(&model, &e)
        .into_iter()
        .map(|p| pose.project(p))
        .collect();
    let img = rasterize(
        &MeshDraw {
            positions: &truth,
            uvs: &model.uvs,
            triangles: &model.mesh.triangles,
        },
        &model.texture,
        &background,
    )
    .image;
    let truth2: Vec<Vec2> = truth.iter().map(|p| p.truncate()).collect();
    let y = luma(&img);
    let colours = model.mesh.colouring();
    let adapter = Adapter::new(model, EomOrder::Sequential);
    let mut backends: Vec<(&str, Box<dyn Kernels>)> = vec![("cpu", Box::new(CpuKernels))];
    let software = std::env::var("FACECALL_BENCH_HARDWARE").is_err();
    match facecall::gpu::context::GpuContext::new(software)
        .map_err(|e| e.to_string())
        .and_then(|ctx| GpuKernels::new(Arc::new(ctx)).map_err(|e| e.to_string()))
    {
        Ok(g) => backends.push(("gpu", Box::new(g))),
        Err(e) => eprintln!("no GPU kernels: {e}"),
    }
    let Some(Prepared { mesh, .. }) =
        adapter.prepare(&CpuKernels, &y, Targets::Known(&truth2), None)
    else {
        panic!("the bench face adapts");
    };
    let coarse = CpuKernels.relax_dm(&mesh, &adapter.dm).positions;
    let sets = colour_sets(&colours, &mesh.fixed);
    eprintln!(
        "{} nodes ({} free, {} colours)",
        mesh.len(),
        sets.order.len(),
        sets.offsets.len() - 1
    );
    for (name, k) in &backends {
        let mut g = c.benchmark_group(format!("adapt/{name}"));
        g.sample_size(20);
        g.bench_function("coarse_dm", |b| b.iter(|| k.relax_dm(&mesh, &adapter.dm)));
        g.bench_function("fine_eom_coloured", |b| {
            b.iter(|| k.relax_eom(&mesh, &coarse, &sets, &adapter.eom))
        });
        if *name == "cpu" {
            g.bench_function("fine_eom_sequential", |b| {
                b.iter(|| eom::sequential(&mesh, &coarse, &adapter.eom))
            });
        }
        g.finish();
    }
}

criterion_group!(benches, adapt);
criterion_main!(benches);
