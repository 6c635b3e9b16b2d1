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
