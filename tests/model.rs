//! The networks on lavapipe with seeded random (untrained) weights: GPU forward vs the CPU
//! reference for S, T and IL; streaming equals full recompute at every frame; hostile weight
//! files give clear errors.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{assert_close, gpu};
use ivmp::geometry::Se2;
use ivmp::geometry::rig::Rig;
use ivmp::model::arch::Variant;
use ivmp::model::config::{CAMERAS, ModelConfig, PAST_FRAMES};
use ivmp::model::cpu;
use ivmp::model::net::{FrameInput, Mode, Net, NetOptions};
use ivmp::model::weights::{BackboneNorm, Weights};
use ivmp::util::Rng;

struct Seq {
    images: Vec<Vec<Vec<u8>>>,
    flows: Vec<Vec<f32>>,
    poses: Vec<Se2>,
}

fn sequence(cfg: &ModelConfig, frames: usize, seed: u64) -> Seq {
    let mut rng = Rng::new(seed);
    let n = cfg.image_w * cfg.image_h;
    let images = (0..frames)
        .map(|_| {
            (0..CAMERAS)
                .map(|_| (0..n * 3).map(|_| rng.int(0, 255) as u8).collect())
                .collect()
        })
        .collect();
    let flows = (0..frames)
        .map(|_| rng.vec(CAMERAS * n * 2, -3.0, 3.0))
        .collect();
    let poses = (0..frames)
        .map(|i| Se2 {
            x: 1.3 * i as f32,
            y: 0.2 * i as f32,
            yaw: 0.03 * i as f32,
        })
        .collect();
    Seq {
        images,
        flows,
        poses,
    }
}

fn frame<'a>(s: &'a Seq, cfg: &ModelConfig, i: usize, flow: bool) -> FrameInput<'a> {
    FrameInput {
        images: std::array::from_fn(|c| s.images[i][c].as_slice()),
        width: cfg.image_w,
        height: cfg.image_h,
        pose: s.poses[i],
        flow: flow.then(|| s.flows[i].as_slice()),
    }
}

/// The five frames ending at `t`, the oldest repeated while the sequence is shorter.
fn window<'a>(
    s: &'a Seq,
    cfg: &ModelConfig,
    t: usize,
    flow: bool,
) -> [FrameInput<'a>; PAST_FRAMES] {
    std::array::from_fn(|k| frame(s, cfg, (t + k).saturating_sub(PAST_FRAMES - 1), flow))
}

fn gpu_vs_cpu(variant: Variant, norm: BackboneNorm) {
    gpu_vs_cpu_at(&ModelConfig::small(), variant, norm);
}

fn gpu_vs_cpu_at(cfg: &ModelConfig, variant: Variant, norm: BackboneNorm) {
    let cfg = cfg.clone();
    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    let w = Weights {
        backbone_norm: norm,
        ..Weights::random(&cfg, variant, 42)
    };
    let seq = sequence(&cfg, PAST_FRAMES, 7);
    let frames = window(&seq, &cfg, PAST_FRAMES - 1, variant.has_flow());
    let ego = [0.0, 0.0, 0.0, 0.01, 8.0, 0.3];
    let mut net = Net::build(gpu(), &w, &rig, &NetOptions::native(&w, Mode::Full)).unwrap();
    net.run(&frames, ego).unwrap();
    let want = cpu::forward(&w, &rig, &frames, ego).unwrap();
    let got = net.logits().unwrap();
    let scale = want.logits.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(scale > 1e-3, "degenerate logits");
    assert_close(
        &format!("{} logits", variant.name()),
        got,
        &want.logits,
        1e-3,
        1e-3,
    );
    assert_close(
        &format!("{} maps", variant.name()),
        net.maps().unwrap(),
        &want.maps,
        1e-4,
        1e-3,
    );
    if let Some(t) = net.il_trajectory().unwrap() {
        assert_close("il trajectory", t, want.il.as_ref().unwrap(), 1e-3, 1e-3);
    }
}

/// Both backbone normalisations: BN folded with running statistics (schema 1) and by each
/// frame's statistics (the full-mode graph normalises its 30 images as five groups).
#[test]
fn student_gpu_forward_matches_cpu_reference() {
    gpu_vs_cpu(Variant::Student, BackboneNorm::Frame);
    gpu_vs_cpu(Variant::Student, BackboneNorm::Running);
}

/// The small trunk at feature stride 4 (`small4`: block 2 keeps its resolution): the lift
/// gets 44 x 16 feature pixels per camera, four times stride 8's, and the GPU graph still
/// matches the CPU reference.
#[test]
fn the_stride_4_config_matches_cpu_reference_with_four_times_the_rays() {
    let (c8, c4) = (ModelConfig::small(), ModelConfig::small4());
    let strides = |c: &ModelConfig| -> Vec<usize> {
        ivmp::model::arch::Arch::new(c)
            .blocks
            .iter()
            .map(|b| b.stride)
            .collect()
    };
    assert_eq!(strides(&c8), [1, 2, 2, 1]);
    assert_eq!(strides(&c4), [1, 2, 1, 1]);
    let (l8, l4) = (c8.lift(), c4.lift());
    assert_eq!((l4.feat_w(), l4.feat_h()), (44, 8 * 2));
    assert_eq!(l4.feat_w() * l4.feat_h(), 4 * l8.feat_w() * l8.feat_h());
    gpu_vs_cpu_at(&c4, Variant::Student, BackboneNorm::Frame);
    gpu_vs_cpu_at(&c4, Variant::Teacher, BackboneNorm::Frame);
}

/// `small4u`: the trunk to stride 8 as `small`'s, the lift at stride 4 from the head's 2x
/// upsampling plus `backbone.skip` of block 1 (the teacher's flow features 2x up too); random
/// weights, so the skip is far from zero. The GPU graph matches the CPU reference.
#[test]
fn the_upsampled_head_config_matches_cpu_reference() {
    let c = ModelConfig::small4u();
    let arch = ivmp::model::arch::Arch::new(&c);
    let strides: Vec<usize> = arch.blocks.iter().map(|b| b.stride).collect();
    assert_eq!(strides, [1, 2, 2, 1], "the trunk keeps small's strides");
    assert_eq!(arch.skip_from(), Some((1, 24)));
    assert_eq!((c.lift().feat_w(), c.lift().feat_h()), (44, 16));
    gpu_vs_cpu_at(&c, Variant::Student, BackboneNorm::Frame);
    gpu_vs_cpu_at(&c, Variant::Teacher, BackboneNorm::Frame);
}

#[test]
fn teacher_gpu_forward_matches_cpu_reference() {
    gpu_vs_cpu(Variant::Teacher, BackboneNorm::Frame);
}

#[test]
fn il_gpu_forward_matches_cpu_reference() {
    gpu_vs_cpu(Variant::Il, BackboneNorm::Running);
}

/// A safetensors file's bytes with metadata `key` set to `value` (removed for `None`),
/// rewritten by the format's spec alone (u64 header length, JSON header padded to 8 bytes).
fn with_metadata(bytes: &[u8], key: &str, value: Option<&str>) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut h: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let md = h["__metadata__"].as_object_mut().unwrap();
    match value {
        Some(v) => md.insert(key.into(), v.into()),
        None => md.remove(key),
    };
    let mut hb = serde_json::to_vec(&h).unwrap();
    while !hb.len().is_multiple_of(8) {
        hb.push(b' ');
    }
    let mut out = (hb.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&hb);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// `backbone_norm` in the metadata: written and read back, absent = running (schema 1), a
/// value outside the two is refused naming it; the two modes compute different maps.
#[test]
fn backbone_norm_is_in_the_file_and_changes_the_network() {
    let cfg = ModelConfig::small();
    let w = Weights::random(&cfg, Variant::Student, 3);
    assert_eq!(w.backbone_norm, BackboneNorm::Frame);
    let src = std::path::Path::new("<test>");
    let back = Weights::from_bytes(&w.to_bytes().unwrap(), src).unwrap();
    assert_eq!(back.backbone_norm, BackboneNorm::Frame);
    assert_eq!(back.tensors, w.tensors);
    // Independently of our writer: the safetensors header's metadata holds the key.
    let bytes = w.to_bytes().unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert_eq!(header["__metadata__"]["backbone_norm"], "frame");
    let mut old = w.clone();
    old.metadata
        .insert("backbone_norm".into(), "running".into());
    old.backbone_norm = BackboneNorm::Running;
    let read = Weights::from_bytes(&old.to_bytes().unwrap(), src).unwrap();
    assert_eq!(read.backbone_norm, BackboneNorm::Running);
    assert_ne!(
        read.hash(),
        w.hash(),
        "the hash must tell the two modes apart"
    );
    // A schema-1 file: no key at all.
    let strip = |bytes: &[u8], value: Option<&str>| with_metadata(bytes, "backbone_norm", value);
    let v1 = Weights::from_bytes(&strip(&bytes, None), src).unwrap();
    assert_eq!(v1.backbone_norm, BackboneNorm::Running);
    let bad = Weights::from_bytes(&strip(&bytes, Some("batch")), src).unwrap_err();
    assert!(bad.to_string().contains("batch"), "{bad}");
    // The two modes normalise differently: different maps from the same tensors.
    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    let seq = sequence(&cfg, PAST_FRAMES, 7);
    let frames = window(&seq, &cfg, PAST_FRAMES - 1, false);
    let run = |w: &Weights| {
        let mut net = Net::build(gpu(), w, &rig, &NetOptions::native(w, Mode::Full)).unwrap();
        net.run(&frames, [0.0; 6]).unwrap();
        net.logits().unwrap().to_vec()
    };
    let (a, b) = (run(&w), run(&read));
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(
        diff > 1e-2,
        "frame and running normalisation give the same logits ({diff})"
    );
}

/// `map_pos_weight` in the metadata (schema 3): written as a JSON array when not identity and
/// read back, absent = identity (no key written), anything but four finite positive numbers
/// refused naming the key; the hash tells calibrated from plain files; the planner's weights
/// carry it.
#[test]
fn map_pos_weight_is_in_the_file_and_reaches_the_planner() {
    use ivmp::ops::map_pack::Calibration;
    let cfg = ModelConfig::small();
    let plain = Weights::random(&cfg, Variant::Student, 3);
    assert!(plain.calibration.is_identity());
    let w = Weights {
        calibration: Calibration::new([1.0, 4.0, 4.0, 8.0], "test").unwrap(),
        ..plain.clone()
    };
    let src = std::path::Path::new("<test>");
    let header = |bytes: &[u8]| -> serde_json::Value {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        serde_json::from_slice(&bytes[8..8 + n]).unwrap()
    };
    let bytes = w.to_bytes().unwrap();
    // Independently of our reader: the header's metadata holds the array as JSON text.
    let md = &header(&bytes)["__metadata__"];
    let arr: Vec<f64> = serde_json::from_str(md["map_pos_weight"].as_str().unwrap()).unwrap();
    assert_eq!(arr, vec![1.0, 4.0, 4.0, 8.0]);
    let back = Weights::from_bytes(&bytes, src).unwrap();
    assert_eq!(back.calibration, w.calibration);
    assert_eq!(back.tensors, w.tensors);
    assert!(
        header(&plain.to_bytes().unwrap())["__metadata__"]
            .get("map_pos_weight")
            .is_none()
    );
    // A calibrated file read back and written as identity drops the key.
    let again = Weights {
        calibration: Calibration::IDENTITY,
        ..back.clone()
    };
    let again = Weights::from_bytes(&again.to_bytes().unwrap(), src).unwrap();
    assert!(again.calibration.is_identity());
    assert_ne!(
        w.hash(),
        plain.hash(),
        "the hash must tell calibrated files apart"
    );
    assert_eq!(again.hash(), plain.hash());
    for bad in ["[1,0,4,8]", "[1,4,4]", "[1,4,4,\"x\"]", "4", "[1,-4,4,8]"] {
        let out = with_metadata(&bytes, "map_pos_weight", Some(bad));
        let e = Weights::from_bytes(&out, src).unwrap_err().to_string();
        assert!(e.contains("map_pos_weight"), "{bad}: {e}");
    }
    let cw = ivmp::pipeline::cost_weights(&back).unwrap();
    assert_eq!(cw.calibration, w.calibration);
    assert_eq!(
        cw.w_map,
        ivmp::pipeline::cost_weights(&plain).unwrap().w_map
    );
}

#[test]
fn streaming_equals_full_recompute_at_every_frame() {
    let cfg = ModelConfig::small();
    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    for variant in [Variant::Student, Variant::Teacher] {
        let w = Weights::random(&cfg, variant, 5);
        let seq = sequence(&cfg, 8, 9);
        let mut stream =
            Net::build(gpu(), &w, &rig, &NetOptions::native(&w, Mode::Streaming)).unwrap();
        let mut full = Net::build(gpu(), &w, &rig, &NetOptions::native(&w, Mode::Full)).unwrap();
        let ego = [0.0; 6];
        for t in 0..8 {
            if t == 6 {
                // A scene cut: both restart their history here.
                stream.reset();
            }
            let start = if t >= 6 { 6 } else { 0 };
            stream
                .run(&[frame(&seq, &cfg, t, variant.has_flow())], ego)
                .unwrap();
            let win: [FrameInput; PAST_FRAMES] = std::array::from_fn(|k| {
                let i = (t + k).saturating_sub(PAST_FRAMES - 1).max(start);
                frame(&seq, &cfg, i, variant.has_flow())
            });
            full.run(&win, ego).unwrap();
            assert_close(
                &format!("{} frame {t}", variant.name()),
                stream.logits().unwrap(),
                full.logits().unwrap(),
                1e-4,
                1e-4,
            );
        }
    }
}

fn write_tmp(name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!(
        "ivmp-test-{}-{name}.safetensors",
        std::process::id()
    ));
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn weights_round_trip_and_hostile_files_are_clear_errors() {
    let cfg = ModelConfig::small();
    let w = Weights::random(&cfg, Variant::Student, 3);
    let bytes = w.to_bytes().unwrap();
    let back = Weights::from_bytes(&bytes, std::path::Path::new("mem")).unwrap();
    assert_eq!(back.tensors, w.tensors);
    assert_eq!(back.hash(), w.hash());

    let err = |mutate: &dyn Fn(&mut Weights)| {
        let mut m = w.clone();
        mutate(&mut m);
        let p = write_tmp("m", &m.to_bytes().unwrap());
        let e = Weights::load(&p).unwrap_err().to_string();
        let _ = std::fs::remove_file(&p);
        e
    };
    let e = err(&|m| {
        m.tensors.remove("bev.fusion.d1.conv.weight");
    });
    assert!(
        e.contains("missing tensor \"bev.fusion.d1.conv.weight\"") && e.contains("[16, 160, 3, 3]"),
        "{e}"
    );
    let e = err(&|m| {
        m.tensors.get_mut("backbone.head.bias").unwrap().0 = vec![63];
        m.tensors.get_mut("backbone.head.bias").unwrap().1.pop();
    });
    assert!(
        e.contains("\"backbone.head.bias\": expected shape [64], found [63]"),
        "{e}"
    );
    let e = err(&|m| {
        m.tensors.get_mut("bev.u.conv2.weight").unwrap().1[3] = f32::NAN;
    });
    assert!(
        e.contains("non-finite") && e.contains("bev.u.conv2.weight"),
        "{e}"
    );
    let e = err(&|m| {
        m.tensors
            .insert("extra.weight".into(), (vec![2], vec![0.0, 1.0]));
        m.tensors.remove("planner.w_lane");
    });
    assert!(
        e.contains("unexpected tensor \"extra.weight\"")
            && e.contains("missing tensor \"planner.w_lane\""),
        "{e}"
    );
    // Truncated file.
    let p = write_tmp("trunc", &bytes[..bytes.len() / 2]);
    let e = Weights::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("not a valid safetensors file") && e.contains(&p.display().to_string()),
        "{e}"
    );
    let _ = std::fs::remove_file(&p);
    // Wrong dtype: an f16 tensor where f32 is expected.
    let mut views: Vec<(String, safetensors::tensor::TensorView)> = Vec::new();
    let half = vec![0u8; 2 * 3];
    views.push((
        "planner.w_map".into(),
        safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F16, vec![3], &half)
            .unwrap(),
    ));
    let mut md = std::collections::HashMap::new();
    md.insert("config".to_string(), serde_json::to_string(&cfg).unwrap());
    md.insert("variant".to_string(), "ivmp-s".to_string());
    let b = safetensors::serialize(views, Some(md)).unwrap();
    let e = Weights::from_bytes(&b, std::path::Path::new("f16.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("dtype F16, expected F32"), "{e}");
    // No metadata at all.
    let e = Weights::from_bytes(
        &safetensors::serialize(
            Vec::<(String, safetensors::tensor::TensorView)>::new(),
            None,
        )
        .unwrap(),
        std::path::Path::new("x"),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no `config`"), "{e}");
}

#[test]
fn weights_schema_doc_is_current() {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/weights/SCHEMA.md")).unwrap();
    assert!(
        doc == ivmp::model::arch::schema_markdown(),
        "weights/SCHEMA.md is stale: cargo run --release -- weights-doc > weights/SCHEMA.md"
    );
}

#[test]
fn teacher_with_the_wgsl_flow_estimator_matches_host_flow_from_its_cpu_reference() {
    use ivmp::model::net::FlowSource;
    use ivmp::ops::HostTensor;
    use ivmp::ops::flow::FlowEstimator;
    use ivmp::ops::preprocess::{self, Crop, PreprocessParams};
    let cfg = ModelConfig::small();
    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    let w = Weights::random(&cfg, Variant::Teacher, 8);
    let seq = sequence(&cfg, 3, 4);
    let (iw, ih) = (cfg.image_w, cfg.image_h);
    let est = FlowEstimator::default();
    let opts = NetOptions::new(Mode::Streaming, iw, ih);
    let mut gpu_flow = Net::build(
        gpu(),
        &w,
        &rig,
        &opts.clone().flow(FlowSource::Estimator(est)),
    )
    .unwrap();
    let mut host_flow = Net::build(gpu(), &w, &rig, &opts).unwrap();
    let probe = ivmp::ops::View {
        t: ivmp::gpu::TensorId(0),
        n: 1,
        h: ih,
        w: iw,
        c_total: 3,
        c_off: 0,
        c: 3,
    };
    let pre = |i: usize| -> HostTensor {
        let mut data = Vec::new();
        for c in 0..CAMERAS {
            let p = PreprocessParams::new(
                iw,
                ih,
                0,
                0,
                Crop {
                    x: 0.0,
                    y: 0.0,
                    w: iw as f32,
                    h: ih as f32,
                },
                probe,
            );
            data.extend(preprocess::cpu(&seq.images[i][c], &p).data);
        }
        HostTensor::from_vec(CAMERAS, ih, iw, 3, data)
    };
    let mut prev = HostTensor::zeros(CAMERAS, ih, iw, 3);
    for t in 0..3 {
        let cur = pre(t);
        let flow = est.cpu(&prev, &cur).unwrap();
        let mut f = frame(&seq, &cfg, t, true);
        f.flow = Some(&flow.data);
        host_flow.run(&[f], [0.0; 6]).unwrap();
        gpu_flow
            .run(&[frame(&seq, &cfg, t, false)], [0.0; 6])
            .unwrap();
        assert_close(
            &format!("frame {t}"),
            gpu_flow.logits().unwrap(),
            host_flow.logits().unwrap(),
            2e-3,
            2e-3,
        );
        prev = cur;
    }
}

/// `ivmp run` writes the maps it computed as `maps.safetensors`: decoded here by the format's
/// specification (u64 little-endian header length, JSON header, little-endian f32 data), not by
/// the `safetensors` crate, and compared bit for bit with a network run on the same sample; the
/// plan's states are in `run.json`.
#[test]
fn run_writes_maps_safetensors_and_the_plan() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let weights = root.join("weights/ivmp-s.safetensors");
    let data = root.join("train/tests/fixtures/tiny");
    let out = std::env::temp_dir().join(format!("ivmp-test-run-{}", std::process::id()));
    ivmp::cli::model::run(gpu(), &weights, &data, 0, &out, false, None).unwrap();

    let bytes = std::fs::read(out.join("maps.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let t = &header["maps"];
    assert_eq!(t["dtype"], "F32");
    let shape: Vec<usize> = t["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let (a, b) = (
        t["data_offsets"][0].as_u64().unwrap() as usize,
        t["data_offsets"][1].as_u64().unwrap() as usize,
    );
    let file: Vec<f32> = bytes[8 + n + a..8 + n + b]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(header["__metadata__"]["format"], "ivmp-maps");

    let w = Weights::load(&weights).unwrap();
    let g = w.config.output;
    assert_eq!(shape, vec![11, g.rows, g.cols, 8]);
    let ds = ivmp::data::Dataset::open(&data).unwrap();
    let s = ds.sequence(0).unwrap().sample(0).unwrap();
    let frames: Vec<FrameInput> = (0..PAST_FRAMES)
        .map(|k| FrameInput {
            images: std::array::from_fn(|c| s.images[k][c].as_slice()),
            width: s.width as usize,
            height: s.height as usize,
            pose: s.past_poses[k],
            flow: None,
        })
        .collect();
    let opts = NetOptions::new(Mode::Full, s.width as usize, s.height as usize);
    let mut net = Net::build(gpu(), &w, &ds.rig, &opts).unwrap();
    let ego = [0.0, 0.0, 0.0, s.ego.curvature, s.ego.speed, s.ego.accel];
    net.run(&frames, ego).unwrap();
    let want = net.maps().unwrap();
    assert_eq!(file.len(), want.len());
    assert!(
        file.iter()
            .zip(want)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );

    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    let states = run["plan"]["states"].as_array().unwrap();
    assert_eq!(states.len(), 10);
    assert!(states.iter().all(|s| s.as_array().unwrap().len() == 6));
    std::fs::remove_dir_all(&out).ok();
}

/// A file the way PyTorch's `state_dict` saves it (`safetensors.torch.save_file`): the same
/// tensors plus an int64 `num_batches_tracked` per BatchNorm and no ivmp metadata. Read with
/// the config and variant named, it gives the shipped file's tensors and maps bit for bit.
#[test]
fn a_pytorch_state_dict_file_loads_and_gives_the_shipped_maps() {
    use safetensors::tensor::{Dtype, TensorView};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let shipped = Weights::load(&root.join("weights/ivmp-s.safetensors")).unwrap();
    let mut blobs: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = Vec::new();
    for (name, (shape, data)) in &shipped.tensors {
        blobs.push((
            name.to_string(),
            shape.to_vec(),
            Dtype::F32,
            bytemuck::cast_slice(data).to_vec(),
        ));
        if let Some(bn) = name.strip_suffix(".running_var") {
            blobs.push((
                format!("{bn}.num_batches_tracked"),
                vec![],
                Dtype::I64,
                12345i64.to_le_bytes().to_vec(),
            ));
        }
    }
    assert!(
        blobs.iter().any(|b| b.2 == Dtype::I64),
        "no BatchNorm found"
    );
    let views: Vec<(String, TensorView)> = blobs
        .iter()
        .map(|(n, s, d, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    let src = std::path::Path::new("state_dict.safetensors");
    // Without metadata and without a named config it is refused, saying what to do.
    let e = Weights::from_bytes(&bytes, src).unwrap_err().to_string();
    assert!(e.contains("config") && e.contains("--variant"), "{e}");
    let cfg = ModelConfig::small();
    let mut w = Weights::from_bytes_as(&bytes, src, Some((&cfg, Variant::Student))).unwrap();
    // Without metadata the backbone reads as schema 1 (running statistics); the shipped file
    // says how its backbone normalises, and the host that converted it would say the same.
    assert_eq!(w.backbone_norm, BackboneNorm::Running);
    w.backbone_norm = shipped.backbone_norm;
    // Naming another variant than a file's metadata says is refused.
    let meta = shipped.to_bytes().unwrap();
    let e = Weights::from_bytes_as(&meta, src, Some((&cfg, Variant::Teacher)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("ivmp-s") && e.contains("ivmp-t"), "{e}");

    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    let seq = sequence(&cfg, PAST_FRAMES, 21);
    let frames = window(&seq, &cfg, PAST_FRAMES - 1, false);
    let maps = |w: &Weights| {
        let mut net = Net::build(gpu(), w, &rig, &NetOptions::native(w, Mode::Full)).unwrap();
        net.run(&frames, [0.0, 0.0, 0.0, 0.0, 8.0, 0.0]).unwrap();
        net.maps()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<u32>>()
    };
    assert!(
        maps(&w) == maps(&shipped),
        "maps differ from the shipped file's"
    );
}

/// Source images of another size than the network's: the rig describes them and the network
/// scales it with the images. Images at twice the size (every pixel doubled, which the
/// bilinear resize maps back to the same values up to rounding) with the rig scaled by 2 give
/// the native maps; a rig for another size than the images is refused.
#[test]
fn a_rig_for_larger_source_images_is_scaled_with_them() {
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let rig = Rig::nuscenes_like(w as u32, h as u32);
    let weights = Weights::random(&cfg, Variant::Student, 31);
    let seq = sequence(&cfg, PAST_FRAMES, 32);
    let frames = window(&seq, &cfg, PAST_FRAMES - 1, false);
    let ego = [0.0, 0.0, 0.0, 0.0, 8.0, 0.0];
    let mut native = Net::build(
        gpu(),
        &weights,
        &rig,
        &NetOptions::native(&weights, Mode::Full),
    )
    .unwrap();
    native.run(&frames, ego).unwrap();

    let double = |img: &[u8]| -> Vec<u8> {
        let mut out = vec![0u8; 4 * img.len()];
        for y in 0..2 * h {
            for x in 0..2 * w {
                let (s, d) = (((y / 2) * w + x / 2) * 3, (y * 2 * w + x) * 3);
                out[d..d + 3].copy_from_slice(&img[s..s + 3]);
            }
        }
        out
    };
    let big: Vec<Vec<Vec<u8>>> = frames
        .iter()
        .map(|f| f.images.iter().map(|i| double(i)).collect())
        .collect();
    let big_frames: Vec<FrameInput> = frames
        .iter()
        .zip(&big)
        .map(|(f, b)| FrameInput {
            images: std::array::from_fn(|c| b[c].as_slice()),
            width: 2 * w,
            height: 2 * h,
            pose: f.pose,
            flow: None,
        })
        .collect();
    let big_rig = rig.crop_resize(2.0, 2.0, 0.0, 0.0, 2 * w as u32, 2 * h as u32);
    let opts = NetOptions::new(Mode::Full, 2 * w, 2 * h);
    let mut scaled = Net::build(gpu(), &weights, &big_rig, &opts).unwrap();
    scaled.run(&big_frames, ego).unwrap();
    // The resize's four-tap sums of equal values round differently from a copy at the last bit;
    // a rig left at the source size would put every pillar elsewhere (differences of order 1).
    let (a, b) = (native.maps().unwrap(), scaled.maps().unwrap());
    let (max, _) = ivmp::ops::compare(b, a, 0.0, 0.0);
    println!("max abs difference of the maps: {max:.2e}");
    assert_close("maps from 2x source images", b, a, 1e-5, 1e-4);

    let e = Net::build(gpu(), &weights, &rig, &opts)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("rig") && e.contains(&format!("{}x{}", 2 * w, 2 * h)),
        "{e}"
    );
}

/// The teacher warm start is function-preserving: on the same images (the teacher also gets
/// flow), its maps and logits are the student-graph weights' own, bit for bit on the CPU
/// reference, however the (random) flow branch reacts to the flow.
#[test]
fn teacher_warm_started_from_a_student_computes_what_the_student_computes() {
    let cfg = ModelConfig::small();
    let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
    let s = Weights::random(&cfg, Variant::StudentNd, 11);
    let t = s.teacher_from_student(5).unwrap();
    assert_eq!(t.variant, Variant::Teacher);
    assert!(t.metadata.contains_key("warm_start"));
    let seq = sequence(&cfg, PAST_FRAMES, 3);
    let ego = [0.0, 0.0, 0.0, 0.0, 6.0, 0.1];
    let want = cpu::forward(&s, &rig, &window(&seq, &cfg, PAST_FRAMES - 1, false), ego).unwrap();
    let got = cpu::forward(&t, &rig, &window(&seq, &cfg, PAST_FRAMES - 1, true), ego).unwrap();
    assert_close("warm teacher logits", &got.logits, &want.logits, 1e-6, 1e-6);
    assert_close("warm teacher maps", &got.maps, &want.maps, 1e-6, 1e-6);
    // A real teacher (random mix) does not: the check above can fail.
    let other = Weights::random(&cfg, Variant::Teacher, 5);
    let o = cpu::forward(
        &other,
        &rig,
        &window(&seq, &cfg, PAST_FRAMES - 1, true),
        ego,
    )
    .unwrap();
    assert!(
        o.maps
            .iter()
            .zip(&want.maps)
            .any(|(a, b)| (a - b).abs() > 1e-3)
    );
    let il = Weights::random(&cfg, Variant::Il, 1);
    let e = il.teacher_from_student(5).unwrap_err().to_string();
    assert!(e.contains("ivmp-il"), "{e}");
}

/// S and S-ND share one schema: either's weights start the other; a teacher's do not.
#[test]
fn student_weights_relabel_between_s_and_s_nd_only() {
    let cfg = ModelConfig::small();
    let nd = Weights::random(&cfg, Variant::StudentNd, 2);
    let s = nd.clone().relabel(Variant::Student).unwrap();
    assert_eq!(s.variant, Variant::Student);
    assert_eq!(s.tensors, nd.tensors);
    assert_eq!(s.metadata["relabelled_from"], "ivmp-s-nd");
    let e = Weights::random(&cfg, Variant::Teacher, 2)
        .relabel(Variant::Student)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ivmp-t") && e.contains("ivmp-s"), "{e}");
}

/// Weights of one config go on at another of the same schema (small -> small4: strides only)
/// and are refused, naming both, at one of another schema (paper).
#[test]
fn weights_reconfigure_between_configs_of_one_schema_only() {
    let w = Weights::random(&ModelConfig::small(), Variant::Teacher, 3);
    let w4 = w.clone().reconfigure(&ModelConfig::small4()).unwrap();
    assert_eq!(w4.config, ModelConfig::small4());
    assert_eq!(w4.tensors, w.tensors);
    assert_eq!(w4.metadata["reconfigured_from"], "small");
    // small -> small4u adds the skip, at zero; every other tensor is the same.
    let wu = w.clone().reconfigure(&ModelConfig::small4u()).unwrap();
    for (name, t) in &wu.tensors {
        match w.tensors.get(name) {
            Some(old) => assert_eq!(t, old, "{name}"),
            None => {
                assert!(name.starts_with("backbone.skip."), "{name}");
                assert!(t.1.iter().all(|v| *v == 0.0), "{name} is not zero");
            }
        }
    }
    assert_eq!(wu.tensors.len(), w.tensors.len() + 2);
    // The way back would drop trained tensors: refused.
    let e = wu
        .reconfigure(&ModelConfig::small())
        .unwrap_err()
        .to_string();
    assert!(e.contains("small4u"), "{e}");
    let e = w
        .reconfigure(&ModelConfig::paper())
        .unwrap_err()
        .to_string();
    assert!(e.contains("small") && e.contains("paper"), "{e}");
}

/// The paper config's student builds and runs a streaming frame (maps `[11, 200, 200, 8]`,
/// finite, each class pair summing to 1): its 200 x 200 maps are not whole 16 x 4 tiles of U's
/// fused tail, so their 2x2 means stay `Resample::Down2x` nodes, where the small config's 128 x
/// 128 maps take them from the tail (CPU adapters).
#[test]
fn the_paper_config_builds_and_runs_with_its_downsample_nodes() {
    let gpu = gpu();
    for cfg in [ModelConfig::small(), ModelConfig::paper()] {
        let w = Weights::random(&cfg, Variant::Student, 5);
        let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
        let mut net = Net::build(gpu, &w, &rig, &NetOptions::native(&w, Mode::Streaming)).unwrap();
        let downs = net
            .graph
            .node_names()
            .filter(|n| n.starts_with("bev.step") && n.ends_with(".down"))
            .count();
        let fused = gpu.is_software() && cfg.output.cols.is_multiple_of(16);
        assert_eq!(downs, if fused { 0 } else { 10 }, "{}", cfg.name);
        if cfg.name != "paper" {
            continue;
        }
        let s = sequence(&cfg, 1, 77);
        net.run(&[frame(&s, &cfg, 0, false)], [0.0; 6]).unwrap();
        let maps = net.maps().unwrap();
        assert_eq!(maps.len(), 11 * 200 * 200 * 8);
        assert!(maps.iter().all(|v| v.is_finite()), "non-finite paper maps");
        for pair in maps.chunks(2) {
            assert!((pair[0] + pair[1] - 1.0).abs() < 1e-5, "{pair:?}");
        }
    }
}
