//! Writes seed corpora: `cargo run --example seed` (from fuzz/) fills
//! corpus/{frame_packet,setup_packet,fcv_stream}/ with valid inputs.

use std::fs;
use std::path::Path;

use facecall::codec::decoder::Decoder;
use facecall::codec::fcv;

fn put(dir: &Path, name: &str, bytes: &[u8]) {
    fs::create_dir_all(dir).expect("corpus dir");
    fs::write(dir.join(name), bytes).expect("corpus file");
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    let (setup, from_place) = facecall_fuzz::setup();
    let body = setup.to_bytes();
    let sealed = facecall::codec::packet::seal_setup(&body);
    let mut decoder = Decoder::new(&sealed, None).expect("the hand-made setup decodes");
    let layout = decoder.layout().clone();
    let frames = facecall_fuzz::frames(&layout);
    for (i, f) in frames.iter().enumerate() {
        assert!(facecall::codec::packet::FrameParams::read(f, &layout).is_ok());
        decoder
            .frame(&facecall::gpu::cpu::CpuKernels, f)
            .expect("a seed frame decodes");
        put(&root.join("frame_packet"), &format!("valid{i}"), f);
    }
    let sp = root.join("setup_packet");
    put(&sp, "sealed", &[&[0u8][..], &sealed].concat());
    put(&sp, "body", &[&[1u8][..], &body].concat());
    put(&sp, "sealed_fixed", &[&[2u8][..], &sealed].concat());
    let au = facecall_fuzz::setup_with(facecall::codec::motion::MotionBasis::ActionUnits)
        .0
        .to_bytes();
    assert!(facecall::codec::setup::Setup::from_bytes(&au).is_ok());
    put(&sp, "body_au", &[&[1u8][..], &au].concat());
    let mut stream = Vec::new();
    fcv::write(&mut stream, &sealed, &frames).expect("fcv");
    put(&root.join("fcv_stream"), "valid", &stream);
    println!(
        "setup body {} B, sealed {} B, placements from toi::place: {from_place}, layout {layout:?}, \
         {} frames",
        body.len(),
        sealed.len(),
        frames.len()
    );
}
