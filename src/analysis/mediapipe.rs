//! Which vertex of MediaPipe's 468-vertex face mesh each named point is: the iBUG-68 points
//! the analysis reports and the 27 fiducial points of §5.2 the model's landmarks use.

/// MediaPipe vertex of each iBUG-68 point (image left/right as in iBUG: 36 is the outer corner
/// of the eye on the image's left, MediaPipe's "right eye"). The widely used MediaPipe→dlib
/// correspondence; the chin points 4–12 are the face-oval vertices, 27–30 the nose ridge.
pub const IBUG_TO_MEDIAPIPE: [u32; 68] = [
    162, 234, 93, 58, 172, 136, 149, 148, 152, 377, 378, 365, 397, 288, 323, 454, 389, // jaw
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300, // brows (upper edge)
    168, 197, 5, 4, // nose ridge
    98, 97, 2, 326, 327, // nose base
    33, 160, 158, 133, 153, 144, // eye on the image's left
    362, 385, 387, 263, 373, 380, // eye on the image's right
    61, 39, 37, 0, 267, 269, 291, 321, 314, 17, 84, 91, // outer lips
    78, 82, 13, 312, 308, 317, 14, 87, // inner lips
];

/// MediaPipe vertex of each of the 27 fiducial points of §5.2, in the order of
/// `analysis::templates::FIDUCIALS`: brows (ends and top), eye corners, lid apexes, nose sides
/// (top by the bridge, wing), mouth corners, lip midpoints, and the hair line as the mesh's top
/// outline (the canonical mesh ends at the upper forehead, where a hair line starts on most
/// faces). Chosen by position on the canonical model; mirror pairs are symmetric.
pub const FIDUCIAL_TO_MEDIAPIPE: [u32; 27] = [
    70, 105, 107, 336, 334, 300, // brows
    33, 133, 362, 263, // eye corners
    159, 145, 386, 374, // lid apexes
    188, 129, 358, 412, // nose sides
    61, 291, 0, 17, // mouth corners, lips
    103, 67, 10, 297, 332, // hair line
];
