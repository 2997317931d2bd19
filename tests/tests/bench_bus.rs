//! `bench bus` over real peer processes: every figure it prints is there and computed, and the
//! raw data-flow relays (`plugin df-*`) answer over iceoryx2 and Zenoh. Timings are not checked
//! here; they belong to the benchmark itself.

use std::process::{Command, Stdio};

#[test]
fn bench_bus_reports_ticks_beside_the_raw_transport() {
    let out = Command::new(env!("CARGO_BIN_EXE_auv-test-peer"))
        .args(["bench", "bus", "--buses", "in-process,iceoryx2,zenoh"])
        .args(["--layouts", "sim-group", "--batches", "1"])
        .args(["--ticks", "100", "--round-trips", "200", "--json"])
        .stdin(Stdio::null())
        .env("AUV_LOG", "warn,zenoh=error")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let results = v["results"].as_array().unwrap();
    let buses: Vec<&str> = results.iter().map(|r| r["bus"].as_str().unwrap()).collect();
    assert_eq!(buses, ["in-process", "iceoryx2", "zenoh"]);
    for r in results {
        let p50 = |x: &serde_json::Value| x["p50_us"].as_f64().unwrap();
        let rtt = p50(&r["raw_round_trip_64B"]);
        let flow = p50(&r["raw_dataflow_64B"]);
        assert_eq!(r["raw_round_trip_64B"]["n"], 200, "{r}");
        assert_eq!(r["raw_dataflow_64B"]["n"], 100, "{r}");
        assert!(rtt > 0.0 && flow > 0.0, "{r}");
        let ratio = r["raw_dataflow_over_raw_rtt_p50"].as_f64().unwrap();
        assert!((ratio - flow / rtt).abs() < 1e-9 * ratio, "{r}");
        let ticks = r["ticks"].as_array().unwrap();
        assert_eq!(ticks.len(), 1, "{r}");
        let t = &ticks[0];
        assert_eq!(t["plugin_peers"], 4, "{t}");
        assert_eq!(t["tick"]["n"], 100, "{t}");
        let tick = p50(&t["tick"]);
        let over_flow = t["tick_p50_over_raw_dataflow_p50"].as_f64().unwrap();
        assert!((over_flow - tick / flow).abs() < 1e-9 * over_flow, "{t}");
        assert!(t["env_steps_per_s"].as_f64().unwrap() > 0.0, "{t}");
    }
}
