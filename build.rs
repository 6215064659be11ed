//! Compiles `proto/` with `protox` (pure Rust): no system `protoc` is needed. With the `cuda`
//! feature, also tells the linker where the CUDA toolkit's own libraries are.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "proto/bevvlm/v1/planner.proto",
        "proto/bevvlm/v1/dataset.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(files, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("bevvlm_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        // The BEV tensor is read where it arrives: `bytes::Bytes` slices the decode buffer
        // instead of copying tens of megabytes into a fresh `Vec<u8>`.
        .bytes(".bevvlm.v1.BevTensor.data")
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;

    // The toolkit wheels' libraries need each other (libcublas -> libcublasLt): `-rpath-link`
    // lets the linker resolve those NEEDED entries without putting a path into the binary.
    // Given here, for this package's links only, rather than in RUSTFLAGS, so that a CUDA
    // build shares every other crate's artifacts with the CPU build in one target directory
    // (RUSTFLAGS is part of every crate's fingerprint). `CUDA_ROOT` is set by
    // tools/cuda/build.sh.
    println!("cargo:rerun-if-env-changed=CUDA_ROOT");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some()
        && let Some(root) = std::env::var_os("CUDA_ROOT")
    {
        let lib = std::path::Path::new(&root).join("lib");
        println!("cargo:rustc-link-arg=-Wl,-rpath-link,{}", lib.display());
    }
    Ok(())
}
