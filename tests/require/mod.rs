//! A test that needs what a machine may lack (Mesa's lavapipe, `../shared/data`) skips with the
//! reason where it is missing, except under `FACECALL_REQUIRE_ALL=1` (set by `.ci/run`): there
//! the skip is a failure, so that a green CI run means every test ran.

/// Says why a test does not run, or fails it where every test must run.
pub fn missing(what: &str) {
    if std::env::var_os("FACECALL_REQUIRE_ALL").is_some_and(|v| v != "0") {
        panic!("{what}; FACECALL_REQUIRE_ALL is set, so this test must run here");
    }
    eprintln!("skipping: {what}");
}
