//! Analysis: head tracking (§3.2) and facial-organ localization (§3.3).
