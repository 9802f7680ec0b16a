//! With the `ffmpeg` feature a binary holds two dav1d implementations: rav1d (the built-in AV1
//! decoder, whose dav1d C API functions are `#[no_mangle]`) and the system libdav1d that
//! libavcodec calls. An ELF executable exports its own definitions of symbols that shared
//! libraries reference, so libavcodec's `dav1d_open` / `dav1d_get_picture` calls would bind to
//! rav1d's, whose structs differ from the libdav1d libavcodec was built against: a crash. Keeping
//! every static (rlib) symbol out of the dynamic symbol table (`--exclude-libs=ALL`) leaves
//! libavcodec with its own libdav1d. This covers strata-data's own tests; strata-cli does the same
//! for its `video` feature.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let ffmpeg = std::env::var_os("CARGO_FEATURE_FFMPEG").is_some();
    if ffmpeg && elf_target() {
        println!("cargo:rustc-link-arg-tests=-Wl,--exclude-libs=ALL");
    }
}

/// Unix targets with ELF linkers (macOS's two-level namespaces do not interpose).
fn elf_target() -> bool {
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let family = std::env::var("CARGO_CFG_TARGET_FAMILY").unwrap_or_default();
    family == "unix"
        && !matches!(
            os.as_str(),
            "macos" | "ios" | "tvos" | "watchos" | "visionos"
        )
}
