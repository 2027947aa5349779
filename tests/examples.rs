//! The examples run, so they never rot.

#[test]
fn quickstart_example_runs() {
    // cargo builds examples next to the test binaries' folder: target/<profile>/examples.
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(|d| d.parent()).unwrap().join("examples/quickstart");
    let out = std::process::Command::new(&path)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("core: residual norm") && text.contains("\"mode\":\"pres\""), "{text}");
    assert!(text.contains("\"probe_used\":true"), "{text}");
}
