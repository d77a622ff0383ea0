//! The page server's path resolution never leaves the web root.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(path) = std::str::from_utf8(data) else { return };
    let root = std::env::temp_dir().join("teleop-fuzz-web");
    let _ = std::fs::create_dir_all(root.join("src"));
    let _ = std::fs::write(root.join("index.html"), "x");
    if let Some(p) = teleop_operator::web::resolve_static(&root, path) {
        let canon = p.canonicalize().unwrap();
        assert!(canon.starts_with(root.canonicalize().unwrap()), "{path:?} -> {canon:?}");
        assert!(!p.components().any(|c| matches!(c, std::path::Component::ParentDir)));
    }
});
