//! Every WGSL file under `src/gpu/shaders/` must parse and validate with naga, with all
//! validation flags. The directory is enumerated, so a new shader is covered without touching
//! this test; otherwise a broken shader would only show at pipeline creation, on the user's
//! machine, as a silent CPU fallback.

use std::path::Path;

#[test]
fn all_shaders_parse_and_validate() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // The compute kernels, and the renderer's vertex/fragment shader.
    let mut paths: Vec<_> = ["src/gpu/shaders", "src/render"]
        .iter()
        .flat_map(|d| {
            let dir = root.join(d);
            std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
                .filter_map(|e| e.ok().map(|e| e.path()))
        })
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .collect();
    paths.sort();
    assert!(!paths.is_empty(), "no .wgsl files");

    let mut failures = Vec::new();
    for path in &paths {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let src = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {name}: {e}"));
        let module = match naga::front::wgsl::parse_str(&src) {
            Ok(m) => m,
            Err(e) => {
                failures.push(format!(
                    "{name}: parse error:\n{}",
                    e.emit_to_string_with_path(&src, &name)
                ));
                continue;
            }
        };
        let mut validator = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        );
        if let Err(e) = validator.validate(&module) {
            failures.push(format!(
                "{name}: validation error:\n{}",
                e.emit_to_string_with_path(&src, &name)
            ));
            continue;
        }
        let entries: Vec<_> = module
            .entry_points
            .iter()
            .map(|e| e.name.as_str())
            .collect();
        if entries.is_empty() {
            failures.push(format!("{name}: no entry points"));
            continue;
        }
        println!("ok  {name}: entry points {entries:?}");
    }
    assert!(
        failures.is_empty(),
        "{} of {} shaders failed:\n{}",
        failures.len(),
        paths.len(),
        failures.join("\n")
    );
}
