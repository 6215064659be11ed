//! Compiles `proto/` with `protox` (pure Rust): no system `protoc` is needed.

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
    Ok(())
}
