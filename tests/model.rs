//! The generic mesh, its feature map and the renderer.

use facecall::model::{FaceMesh, Region};

#[test]
fn generic_mesh_is_refined_where_the_thesis_needs_density() {
    let m = FaceMesh::generic();
    let counts: Vec<_> = Region::TABLE
        .iter()
        .map(|&r| (r.label(), m.region_count(r)))
        .collect();
    println!("{} vertices, {} triangles, {counts:?}", m.len(), m.triangles.len());
    // The thesis's model: ~190 vertices an eye, ~310 the mouth.
    assert!(m.region_count(Region::EyeLeft) >= 150, "{counts:?}");
    assert!(m.region_count(Region::EyeRight) >= 150, "{counts:?}");
    assert!(m.region_count(Region::Mouth) >= 250, "{counts:?}");
    // Every triangle is real and the outline closes around the face.
    assert!(m.triangles.iter().all(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2]));
    assert!(m.oval.len() >= 36);
}

#[test]
fn debug_counts() {
    let text = std::fs::read_to_string("assets/face_model/canonical_face_model.obj").unwrap();
    let m = FaceMesh::from_obj(&text).unwrap();
    let counts: Vec<_> = Region::TABLE.iter().map(|&r| (r.label(), m.region_count(r))).collect();
    println!("base {} {:?} oval {} p33 {:?} p133 {:?} p105 {:?}", m.len(), counts, m.oval.len(), m.positions[33], m.positions[133], m.positions[105]);
}
