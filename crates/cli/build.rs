//! With the `video` feature (FFmpeg's libraries), keep rav1d's `#[no_mangle]` dav1d functions out
//! of the executable's dynamic symbol table, so libavcodec keeps calling the system libdav1d
//! instead of binding to them (see crates/data/build.rs for why that would crash).
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let video = std::env::var_os("CARGO_FEATURE_VIDEO").is_some();
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let family = std::env::var("CARGO_CFG_TARGET_FAMILY").unwrap_or_default();
    let elf = family == "unix"
        && !matches!(
            os.as_str(),
            "macos" | "ios" | "tvos" | "watchos" | "visionos"
        );
    if video && elf {
        println!("cargo:rustc-link-arg=-Wl,--exclude-libs=ALL");
    }
}
