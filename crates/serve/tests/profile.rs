//! Robot profiles: the built-in LIBERO mapping and JSON profiles for other robots.

use strata_serve::server::RobotProfile;

#[test]
fn libero_and_json_profiles() {
    let p = RobotProfile::load("libero").unwrap();
    assert_eq!(
        p.images[0],
        ("observation/image".into(), "base_0_rgb".into())
    );
    assert_eq!(
        (p.state.as_str(), p.prompt.as_str(), p.action_dim),
        ("observation/state", "prompt", 7)
    );
    // openpi's pi0_libero: extra_delta_transform=True, make_bool_mask(6, -1).
    assert_eq!(p.delta_action_dims, 6);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("aloha.json");
    std::fs::write(
        &path,
        r#"{"name": "aloha", "images": [["cam_high", "base_0_rgb"], ["cam_left_wrist", "left_wrist_0_rgb"],
            ["cam_right_wrist", "right_wrist_0_rgb"]], "state": "state", "prompt": "prompt", "action_dim": 14}"#,
    )
    .unwrap();
    let p = RobotProfile::load(path.to_str().unwrap()).unwrap();
    assert_eq!((p.images.len(), p.action_dim), (3, 14));
    assert_eq!(
        p.delta_action_dims, 0,
        "absolute actions unless a profile says otherwise"
    );

    std::fs::write(&path, r#"{"name": "x", "images": [["cam", "base_0_rgb"]], "state": "s", "prompt": "p", "action_dim": 7, "delta_action_dims": 8}"#).unwrap();
    let err = RobotProfile::load(path.to_str().unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("delta_action_dims 8 exceeds action_dim 7"),
        "{err}"
    );

    std::fs::write(&path, r#"{"name": "x", "images": [["cam", "top_rgb"]], "state": "s", "prompt": "p", "action_dim": 7}"#).unwrap();
    let err = RobotProfile::load(path.to_str().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown slot \"top_rgb\""), "{err}");
    let err = RobotProfile::load("franka").unwrap_err().to_string();
    assert!(err.contains("known: libero"), "{err}");
}
