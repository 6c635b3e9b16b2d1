//! The embedding API: a few streamed frames give maps and an evaluated plan; bad input is a
//! typed error naming the field, never a panic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use ivmp::engine::Engine;
use ivmp::model::config::ModelConfig;
use ivmp::plan::route::Route;

fn engine() -> Engine {
    common::engine(2)
}

#[test]
fn streamed_frames_give_maps_and_an_evaluated_plan_and_bad_input_is_refused() {
    let mut e = engine();
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let imgs: Vec<Vec<u8>> = (0..6).map(|c| vec![(30 * c) as u8; w * h * 3]).collect();
    let route = Route::straight(3.5, 1, 1, 10.0);
    let mut last_plan = None;
    for k in 0..3 {
        let out = e.step(&common::frame(&imgs, k, &route, w, h)).unwrap();
        assert_eq!(out.maps.len(), 11 * 128 * 128 * 8);
        // Probabilities of each class pair sum to one.
        assert!(out.maps.chunks(2).all(|p| (p[0] + p[1] - 1.0).abs() < 1e-4));
        assert!(out.explanation.total.is_finite());
        // Five runners-up, or the full ranking (winner included) when the safe stop was taken.
        assert!(out.top_k.len() <= 6);
        last_plan = Some(out.plan);
    }
    // Determinism: the same frames after a reset give the same plan bits.
    e.reset();
    let mut again = None;
    for k in 0..3 {
        again = Some(e.step(&common::frame(&imgs, k, &route, w, h)).unwrap().plan);
    }
    assert_eq!(last_plan, again);

    // Stamps must increase.
    let err = e
        .step(&common::frame(&imgs, 1, &route, w, h))
        .unwrap_err()
        .to_string();
    assert!(err.contains("stamp"), "{err}");
    // A camera with the wrong byte count is named.
    let short = vec![0u8; 10];
    let mut f = common::frame(&imgs, 9, &route, w, h);
    f.images[4] = &short;
    let err = e.step(&f).unwrap_err().to_string();
    assert!(err.contains("CAM_BACK_LEFT"), "{err}");
    // Non-finite pose and a one-point route.
    let mut f = common::frame(&imgs, 10, &route, w, h);
    f.ego_pose.x = f32::NAN;
    assert!(e.step(&f).unwrap_err().to_string().contains("ego_pose"));
    let bad = Route {
        centre: vec![[0.0, 0.0]],
        ..route.clone()
    };
    assert!(
        e.step(&common::frame(&imgs, 11, &bad, w, h))
            .unwrap_err()
            .to_string()
            .contains("route")
    );
    // The engine still works after refused input.
    assert!(e.step(&common::frame(&imgs, 12, &route, w, h)).is_ok());
}

/// A stack that opened its own device hands it over (`Gpu::from_wgpu`, `Engine::with_gpu`):
/// the engine gives the bits an engine on its own device gives, and `recover` rebuilds on the
/// host's device.
#[test]
fn an_engine_on_the_hosts_device_equals_one_on_its_own() {
    common::lavapipe_env();
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    let own = engine();
    let name = &own.gpu().info.name;
    let adapter = adapters
        .into_iter()
        .find(|a| &a.get_info().name == name)
        .expect("the engine's adapter");
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("host"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .unwrap();
    let gpu = ivmp::gpu::Gpu::from_wgpu(&adapter, &device, &queue).unwrap();
    assert!(!gpu.owns_device());
    // A device opened with fewer storage buffers or textures per stage than the kernels bind
    // is refused, naming the limit.
    for (limit, limits) in [
        (
            "max_storage_buffers_per_shader_stage is 4",
            wgpu::Limits {
                max_storage_buffers_per_shader_stage: 4,
                ..adapter.limits()
            },
        ),
        (
            "max_storage_textures_per_shader_stage is 1",
            wgpu::Limits {
                max_storage_textures_per_shader_stage: 1,
                ..adapter.limits()
            },
        ),
    ] {
        let (d, q) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("small host"),
            required_limits: limits,
            ..Default::default()
        }))
        .unwrap();
        let e = ivmp::gpu::Gpu::from_wgpu(&adapter, &d, &q)
            .err()
            .expect(limit)
            .to_string();
        assert!(e.contains(limit), "{e}");
    }
    let cfg = ModelConfig::small();
    let opts = common::options(2);
    let mut hosted = Engine::with_gpu(gpu, opts).unwrap();
    let mut own = own;
    let route = Route::straight(3.5, 1, 1, 10.0);
    let imgs: Vec<Vec<u8>> = (0..6)
        .map(|c| vec![(25 * c) as u8; cfg.image_w * cfg.image_h * 3])
        .collect();
    for k in 0..3 {
        if k == 2 {
            hosted.recover().unwrap();
            own.reset();
        }
        let f = common::frame(&imgs, k, &route, cfg.image_w, cfg.image_h);
        let (a, b) = (own.step(&f).unwrap(), hosted.step(&f).unwrap());
        assert!(
            a.maps
                .iter()
                .zip(&b.maps)
                .all(|(x, y)| x.to_bits() == y.to_bits())
        );
        assert_eq!(a.plan, b.plan);
    }
}

/// A deadline the GPU cannot meet is a typed timeout error, and the engine then refuses frames
/// until `recover`.
#[test]
fn a_missed_readback_deadline_is_a_typed_timeout() {
    common::lavapipe_env();
    let cfg = ModelConfig::small();
    let mut e = Engine::new(ivmp::engine::EngineOptions {
        readback_timeout: Some(std::time::Duration::from_nanos(1)),
        ..common::options(3)
    })
    .unwrap();
    let route = Route::straight(3.5, 1, 1, 10.0);
    let imgs: Vec<Vec<u8>> = (0..6)
        .map(|_| vec![90u8; cfg.image_w * cfg.image_h * 3])
        .collect();
    let err = e
        .step(&common::frame(&imgs, 0, &route, cfg.image_w, cfg.image_h))
        .unwrap_err();
    assert!(
        matches!(err, ivmp::Error::Timeout { .. }),
        "expected a timeout, got {err}"
    );
    assert!(e.failure().is_some());
    let again = e
        .step(&common::frame(&imgs, 1, &route, cfg.image_w, cfg.image_h))
        .unwrap_err();
    assert!(again.to_string().contains("recover()"), "{again}");
}

/// The engine's frame graph packs the planner's maps in the network's last softmax: no
/// `plan.maps` node, `M.softmax` runs `softmax_maps`; and its plan equals, bit for bit, the
/// plan of a standalone planner (its own packing node) on the same maps, route and ego state.
#[test]
fn the_fused_maps_path_plans_like_a_standalone_planner_on_the_same_maps() {
    let plain = fused_vs_standalone(ivmp::ops::map_pack::Calibration::IDENTITY);
    // Weights whose maps were trained with positive weights: both packings read them through
    // the file's calibration, and the planner scores the lower (calibrated) probabilities.
    let cal = ivmp::ops::map_pack::Calibration::new([1.5, 4.0, 4.0, 8.0], "test").unwrap();
    let calibrated = fused_vs_standalone(cal);
    for (k, (a, b)) in plain.iter().zip(&calibrated).enumerate() {
        let (a, b) = (a.safe_stop.costs, b.safe_stop.costs);
        assert!(
            b.vehicle < a.vehicle && b.pedestrian < a.pedestrian,
            "frame {k}: calibrated {b:?} vs plain {a:?}"
        );
        assert!(b.non_drivable != a.non_drivable, "frame {k}");
        assert_eq!(b.route, a.route, "frame {k}");
    }
}

/// Three streamed frames through the pipeline and a standalone planner on its maps (weights
/// read through `calib`): the plans, equal.
fn fused_vs_standalone(calib: ivmp::ops::map_pack::Calibration) -> Vec<ivmp::plan::Plan> {
    use ivmp::model::net::{FrameInput, Mode, NetOptions};
    use ivmp::pipeline::{Pipeline, cost_weights};
    use ivmp::plan::{Maps, Planner};
    let opts = common::options(5);
    let gpu = common::gpu();
    let weights = ivmp::model::weights::Weights {
        calibration: calib,
        ..opts.weights.clone().unwrap()
    };
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let net = NetOptions::new(Mode::Streaming, w, h);
    let mut pipe = Pipeline::build(gpu, &weights, &opts.rig, &net, &opts.planner).unwrap();
    let names: Vec<String> = pipe.net.graph.node_names().map(String::from).collect();
    assert!(!names.iter().any(|n| n == "plan.maps"), "{names:?}");
    assert!(names.iter().any(|n| n == "M.softmax"));
    let mut standalone =
        Planner::new(gpu, &opts.planner, &cost_weights(&weights).unwrap()).unwrap();
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(0.01, 3.5, 9.0)
    };
    let mut rng = ivmp::util::Rng::new(9);
    let mut plans = Vec::new();
    for k in 0..3 {
        let imgs: Vec<Vec<u8>> = (0..6)
            .map(|_| (0..w * h * 3).map(|_| rng.int(0, 255) as u8).collect())
            .collect();
        let frame = FrameInput {
            images: std::array::from_fn(|c| imgs[c].as_slice()),
            width: w,
            height: h,
            pose: ivmp::geometry::Se2 {
                x: 4.0 * k as f32,
                y: 0.0,
                yaw: 0.0,
            },
            flow: None,
        };
        let ego = ivmp::plan::State {
            speed: 8.0,
            accel: 0.2,
            ..Default::default()
        };
        let fused = pipe.step(&[frame], &ego, &route).unwrap();
        let maps = pipe.net.maps().unwrap().to_vec();
        let alone = standalone.plan(&ego, &route, Maps::Host(&maps)).unwrap();
        assert_eq!(fused, alone, "frame {k}");
        assert_eq!(fused.stats.non_finite_map_values, 0);
        plans.push(fused);
    }
    plans
}
