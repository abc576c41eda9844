//! The pipeline's modules import one way: each may use only those before it in `LAYERS`
//! (capture → audio → gpu → render → analysis → model → codec → pipeline → net → live → ui), so the
//! tree reads as the data flows and no two modules depend on each other.

const LAYERS: [&str; 11] = [
    "capture", "audio", "gpu", "render", "analysis", "model", "codec", "pipeline", "net", "live",
    "ui",
];

fn sources(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("src is readable").flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn modules_import_only_the_layers_before_them() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut bad = Vec::new();
    for (rank, layer) in LAYERS.iter().enumerate() {
        let mut files = Vec::new();
        sources(&root.join(layer), &mut files);
        assert!(!files.is_empty(), "src/{layer} has no sources");
        for f in files {
            let text = std::fs::read_to_string(&f).expect("source is readable");
            for later in &LAYERS[rank + 1..] {
                let needle = format!("crate::{later}::");
                let braced = format!("crate::{{{later}");
                if text.contains(&needle) || text.contains(&braced) {
                    bad.push(format!("{} uses {later}", f.display()));
                }
            }
        }
    }
    assert!(
        bad.is_empty(),
        "imports against the pipeline's order:\n{}",
        bad.join("\n")
    );
}
