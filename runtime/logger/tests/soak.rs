//! `valhil bench soak`, flown briefly: the report has every field, for every node and the
//! logger (no figure is asserted: it is a benchmark).

use std::process::Command;

use serde_json::Value;
use valhil_tests::valhil_bin;

#[test]
fn a_short_soak_reports_every_field() {
    let out = Command::new(valhil_bin())
        .args(["bench", "soak", "--duration-s", "8", "--json"])
        .output()
        .expect("spawn valhil bench soak");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench soak failed: {stderr}");
    let r: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("one JSON document ({e}); stderr: {stderr}"));
    assert_eq!(r["exit_code"], 0, "{r}");
    let procs = r["processes"].as_array().expect("processes");
    for name in ["plant", "sensors", "control", "actuators", "logger"] {
        let p = procs
            .iter()
            .find(|p| p["name"] == name)
            .unwrap_or_else(|| panic!("{name} in {r}"));
        assert!(p["pid"].as_u64() > Some(0), "{p}");
        assert!(p["rss_start_kb"].as_u64() > Some(0), "{p}");
        assert!(p["rss_end_kb"].as_u64() > Some(0), "{p}");
        assert!(p["rss_max_kb"].as_u64() >= p["rss_end_kb"].as_u64(), "{p}");
        assert!(p["rss_span_s"].as_f64() > Some(0.0), "{p}");
        assert!(p["rss_growth_mb_per_h"].as_f64().is_some(), "{p}");
        if name == "logger" {
            assert!(p["deadline_misses"].is_null(), "{p}");
        } else {
            assert!(p["deadline_misses"].as_u64().is_some(), "{p}");
        }
    }
    assert!(r["lost_samples"].as_u64().is_some(), "{r}");
    assert!(r["logger_lost_samples"].as_u64().is_some(), "{r}");
    assert!(r["logger_samples"].as_u64() > Some(0), "{r}");
    let sizes = r["rrd_size_per_minute"].as_array().expect("sizes");
    assert!(sizes.len() >= 2, "{r}");
    assert!(sizes.last().unwrap()["bytes"].as_u64() > Some(0), "{r}");
    assert_eq!(sizes.last().unwrap()["files"], 1, "8 s: one file: {r}");
    assert!(r["rrd_bytes_per_min"].as_f64().is_some(), "{r}");
    assert!(r["summary"]["loops"]["control"].is_object(), "{r}");
}
