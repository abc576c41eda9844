//! Frame sources: y4m files, image sequences, cameras; the capture thread.
