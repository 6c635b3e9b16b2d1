//! Every exported function through its Rust `extern "C"` item, the way a C caller uses it:
//! refused arguments give the documented status and a message naming the argument (and leave
//! the engine usable), a real engine streams frames, reports a dropped camera, resets
//! deterministically, recovers and is destroyed. Runs on lavapipe (one engine: kernel
//! compilation dominates).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

use ivmp::ivmp_fallback_code::*;
use ivmp::ivmp_status::*;
use ivmp::*;

/// The embedded network's native image size (ModelConfig::small).
const W: u32 = 176;
const H: u32 = 64;

fn last_error() -> String {
    // SAFETY: never NULL; valid until the next call on this thread, copied out at once.
    unsafe { CStr::from_ptr(ivmp_last_error()) }
        .to_str()
        .unwrap()
        .to_string()
}

/// `status` is `want` and the message names every one of `words`.
#[track_caller]
fn refused(status: ivmp_status, want: ivmp_status, words: &[&str]) {
    let msg = last_error();
    assert_eq!(status, want, "{msg}");
    for w in words {
        assert!(msg.contains(w), "{w:?} not in {msg:?}");
    }
}

fn options() -> ivmp_options {
    ivmp_options {
        weights_path: null(),
        image_width: W,
        image_height: H,
        adapter: null(),
        profile: 0,
    }
}

fn create(o: &ivmp_options) -> (ivmp_status, *mut ivmp_engine) {
    let mut e = null_mut();
    // SAFETY: valid options and out pointer.
    let s = unsafe { ivmp_engine_create(o, &mut e) };
    (s, e)
}

/// The owned data behind one `ivmp_frame`.
struct Data {
    images: Vec<Vec<u8>>,
    route: Vec<f32>,
}

impl Data {
    fn new() -> Data {
        let n = (W * H * 3) as usize;
        Data {
            // A grey gradient per camera, different brightness each.
            images: (0..6)
                .map(|c| {
                    (0..n)
                        .map(|i| ((i / 3) % 256) as u8 / 2 + 20 * c as u8)
                        .collect()
                })
                .collect(),
            // A straight lane ahead, 2 m spacing.
            route: (0..60)
                .flat_map(|i| [-10.0 + 2.0 * i as f32, 0.0])
                .collect(),
        }
    }

    /// Frame `k`: stamps 0.5 s apart, 8 m/s along +x.
    fn frame(&self, k: usize) -> ivmp_frame {
        ivmp_frame {
            images: std::array::from_fn(|c| self.images[c].as_ptr()),
            image_len: std::array::from_fn(|c| self.images[c].len()),
            stamp: 0.5 * k as f64,
            ego_pose: ivmp_pose {
                x: 4.0 * k as f64,
                y: 0.0,
                yaw: 0.0,
            },
            ego_motion: ivmp_motion {
                curvature: 0.0,
                speed: 8.0,
                accel: 0.0,
            },
            route: ivmp_route {
                xy: self.route.as_ptr(),
                points: self.route.len() / 2,
                lane_width: 3.5,
                lanes_left: 1,
                lanes_right: 1,
                speed: 8.0,
            },
        }
    }
}

fn step(
    e: *mut ivmp_engine,
    f: &ivmp_frame,
    plan: &mut ivmp_plan,
    maps: &mut [f32],
) -> ivmp_status {
    // SAFETY: a live engine, a frame over live buffers, outputs valid for their lengths.
    unsafe { ivmp_engine_step(e, f, plan, maps.as_mut_ptr(), maps.len()) }
}

#[test]
fn refused_creation_names_the_argument() {
    let mut e = null_mut();
    // SAFETY: NULL options are refused before use.
    refused(
        unsafe { ivmp_engine_create(null(), &mut e) },
        IVMP_ERR_INVALID_ARGUMENT,
        &["ivmp_engine_create", "options is NULL"],
    );
    assert!(e.is_null());
    // SAFETY: NULL out is refused before use.
    refused(
        unsafe { ivmp_engine_create(&options(), null_mut()) },
        IVMP_ERR_INVALID_ARGUMENT,
        &["out is NULL"],
    );
    let (s, e) = create(&ivmp_options {
        image_width: 0,
        ..options()
    });
    refused(s, IVMP_ERR_INVALID_ARGUMENT, &["options->image_width", "0"]);
    assert!(e.is_null());
    let missing = CString::new("/nonexistent/ivmp.safetensors").unwrap();
    let (s, e) = create(&ivmp_options {
        weights_path: missing.as_ptr(),
        ..options()
    });
    refused(s, IVMP_ERR_IO, &["/nonexistent/ivmp.safetensors"]);
    assert!(e.is_null());
    let not_weights = CString::new(concat!(env!("CARGO_MANIFEST_DIR"), "/include/ivmp.h")).unwrap();
    let (s, _) = create(&ivmp_options {
        weights_path: not_weights.as_ptr(),
        ..options()
    });
    refused(s, IVMP_ERR_IO, &["ivmp.h", "safetensors"]);
    let empty = CString::new("").unwrap();
    let (s, _) = create(&ivmp_options {
        adapter: empty.as_ptr(),
        ..options()
    });
    refused(s, IVMP_ERR_INVALID_ARGUMENT, &["options->adapter", "empty"]);
    let nowhere = CString::new("no-such-adapter-xyz").unwrap();
    let (s, e) = create(&ivmp_options {
        adapter: nowhere.as_ptr(),
        ..options()
    });
    refused(s, IVMP_ERR_GPU, &["no-such-adapter-xyz"]);
    assert!(e.is_null());
    // NULL handles everywhere else.
    let mut plan = ivmp_plan::default();
    let mut n = 0usize;
    let d = Data::new();
    // SAFETY: NULL engines are refused before use.
    unsafe {
        refused(
            ivmp_engine_step(null_mut(), &d.frame(0), &mut plan, null_mut(), 0),
            IVMP_ERR_INVALID_ARGUMENT,
            &["ivmp_engine_step", "engine is NULL"],
        );
        refused(
            ivmp_engine_maps_len(null(), &mut n),
            IVMP_ERR_INVALID_ARGUMENT,
            &["engine is NULL"],
        );
        refused(
            ivmp_engine_reset(null_mut()),
            IVMP_ERR_INVALID_ARGUMENT,
            &["ivmp_engine_reset", "engine is NULL"],
        );
        refused(
            ivmp_engine_recover(null_mut()),
            IVMP_ERR_INVALID_ARGUMENT,
            &["ivmp_engine_recover", "engine is NULL"],
        );
        // free(NULL) semantics, and a success clears the message.
        assert_eq!(ivmp_engine_destroy(null_mut()), IVMP_OK);
    }
    assert_eq!(last_error(), "");
}

#[test]
fn an_engine_streams_frames_and_refuses_bad_ones_without_changing_state() {
    let (s, e) = create(&options());
    assert_eq!(s, IVMP_OK, "{}", last_error());
    assert!(!e.is_null());
    assert_eq!(last_error(), "");

    let mut maps_len = 0usize;
    // SAFETY: live engine, valid out pointer.
    assert_eq!(unsafe { ivmp_engine_maps_len(e, &mut maps_len) }, IVMP_OK);
    assert_eq!(maps_len, 11 * 128 * 128 * 8);
    // SAFETY: NULL out_len is refused before use.
    refused(
        unsafe { ivmp_engine_maps_len(e, null_mut()) },
        IVMP_ERR_INVALID_ARGUMENT,
        &["out_len is NULL"],
    );

    let d = Data::new();
    let mut maps = vec![f32::NAN; maps_len];
    let mut plan = ivmp_plan::default();
    let mut plans = Vec::new();
    for k in 0..3 {
        assert_eq!(
            step(e, &d.frame(k), &mut plan, &mut maps),
            IVMP_OK,
            "{}",
            last_error()
        );
        assert_eq!(last_error(), "");
        // Probabilities of each class pair sum to one.
        assert!(maps.chunks(2).all(|p| (p[0] + p[1] - 1.0).abs() < 1e-4));
        assert!(
            plan.states
                .iter()
                .all(|s| [s.x, s.y, s.heading, s.speed].iter().all(|v| v.is_finite()))
        );
        assert!(plan.explanation.total.is_finite());
        assert!(plan.timing.wall_ms > 0.0);
        assert_eq!(plan.reused_cameras, 0);
        plans.push(plan);
    }

    // Bad lengths: bad input naming the argument; nothing written, nothing committed.
    let before = plan;
    let mut f = d.frame(3);
    f.image_len[3] = 10;
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_BAD_INPUT,
        &["frame->image_len[3]", "CAM_BACK", "33792"],
    );
    refused(
        step(e, &d.frame(3), &mut plan, &mut maps[..100]),
        IVMP_ERR_BAD_INPUT,
        &["maps_len", "100", &maps_len.to_string()],
    );
    let mut f = d.frame(3);
    f.route.points = 1;
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_BAD_INPUT,
        &["frame->route.points", "at least 2"],
    );
    // NULL pointers: invalid argument.
    let mut f = d.frame(3);
    f.route.xy = null();
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_INVALID_ARGUMENT,
        &["frame->route.xy is NULL"],
    );
    let mut f = d.frame(3);
    f.images[1] = null();
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_INVALID_ARGUMENT,
        &["frame->images[1]", "CAM_FRONT_LEFT", "NULL"],
    );
    // SAFETY: NULL frame / plan and a NULL maps buffer with a length are refused before use.
    unsafe {
        refused(
            ivmp_engine_step(e, null(), &mut plan, maps.as_mut_ptr(), maps_len),
            IVMP_ERR_INVALID_ARGUMENT,
            &["frame is NULL"],
        );
        refused(
            ivmp_engine_step(e, &d.frame(3), null_mut(), maps.as_mut_ptr(), maps_len),
            IVMP_ERR_INVALID_ARGUMENT,
            &["out_plan is NULL"],
        );
        refused(
            ivmp_engine_step(e, &d.frame(3), &mut plan, null_mut(), maps_len),
            IVMP_ERR_INVALID_ARGUMENT,
            &["maps_out is NULL", "maps_len"],
        );
    }
    // Values the engine refuses: a stamp that does not increase, a speed out of range.
    refused(
        step(e, &d.frame(2), &mut plan, &mut maps),
        IVMP_ERR_BAD_INPUT,
        &["stamp"],
    );
    let mut f = d.frame(3);
    f.ego_motion.speed = 200.0;
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_BAD_INPUT,
        &["speed", "200"],
    );
    let mut f = d.frame(3);
    f.ego_pose.x = f64::NAN;
    refused(
        step(e, &f, &mut plan, &mut maps),
        IVMP_ERR_BAD_INPUT,
        &["ego_pose"],
    );
    assert_eq!(plan, before, "a refused step wrote the plan");

    // Still in step: frame 3 runs; NULL maps skip the copy.
    // SAFETY: live engine and buffers; NULL maps with length 0.
    let s = unsafe { ivmp_engine_step(e, &d.frame(3), &mut plan, null_mut(), 0) };
    assert_eq!(s, IVMP_OK, "{}", last_error());

    // Dropped camera: the first drop reuses the last image, the second is the safe stop.
    let mut f = d.frame(4);
    f.images[4] = null();
    f.image_len[4] = 0;
    assert_eq!(
        step(e, &f, &mut plan, &mut maps),
        IVMP_OK,
        "{}",
        last_error()
    );
    assert_eq!(plan.reused_cameras, 1 << 4);
    assert_ne!(plan.fallback.code, IVMP_FALLBACK_CAMERA_DROPPED);
    let mut f = d.frame(5);
    f.images[4] = null();
    f.image_len[4] = 0;
    assert_eq!(
        step(e, &f, &mut plan, &mut maps),
        IVMP_OK,
        "{}",
        last_error()
    );
    assert_eq!(plan.fallback.code, IVMP_FALLBACK_CAMERA_DROPPED);
    assert_eq!((plan.fallback.camera, plan.fallback.frames), (4, 2));
    assert_eq!(plan.reused_cameras, 0, "only a first drop reuses");
    // The safe stop decelerates.
    assert!(plan.states[9].speed < 8.0);

    // Reset: the same frames give the same plan bits.
    // SAFETY: live engine.
    assert_eq!(unsafe { ivmp_engine_reset(e) }, IVMP_OK);
    for (k, want) in plans.iter().enumerate() {
        assert_eq!(
            step(e, &d.frame(k), &mut plan, &mut maps),
            IVMP_OK,
            "{}",
            last_error()
        );
        assert_eq!(plan.states, want.states, "frame {k} after reset");
        assert_eq!(plan.explanation, want.explanation, "frame {k} after reset");
    }

    // The handle may move to another thread (used by one at a time). There, recover rebuilds
    // the device; the history starts over, so stamp 0 is accepted again.
    struct Handle(*mut ivmp_engine);
    // SAFETY: the engine is Send (lib.rs asserts it); this thread does not touch it meanwhile.
    unsafe impl Send for Handle {}
    let h = Handle(e);
    let first = plans[0];
    let h = std::thread::spawn(move || {
        let h = h;
        // SAFETY: live engine, used by this thread only.
        let s = unsafe { ivmp_engine_recover(h.0) };
        assert_eq!(s, IVMP_OK, "{}", last_error());
        let mut plan = ivmp_plan::default();
        let mut maps = vec![0.0f32; maps_len];
        assert_eq!(
            step(h.0, &Data::new().frame(0), &mut plan, &mut maps),
            IVMP_OK,
            "{}",
            last_error()
        );
        assert_eq!(plan.states, first.states);
        h
    })
    .join()
    .unwrap();
    let e = h.0;

    // SAFETY: created above, destroyed once.
    assert_eq!(unsafe { ivmp_engine_destroy(e) }, IVMP_OK);
    assert_eq!(last_error(), "");
}

#[test]
fn the_last_error_is_per_thread() {
    let (s, e) = create(&ivmp_options {
        adapter: c"no-such-adapter-abc".as_ptr(),
        ..options()
    });
    assert_eq!(s, IVMP_ERR_GPU);
    assert!(e.is_null());
    // Another thread has its own (empty) message; this one keeps its own.
    assert_eq!(std::thread::spawn(last_error).join().unwrap(), "");
    assert!(last_error().contains("no-such-adapter-abc"));
}
