//! DroneCAN encode + decode time of the ESC loop's messages, and the bus load of the ESC and
//! sensor traffic at the default rates.
//!
//! ```text
//! cargo run --release -p valhil-bench --example codec_bench [iterations]
//! ```

use std::process::ExitCode;

use valhil_bench::can::codec::{DEFAULT_ITERATIONS, bench_codec};
use valhil_drivers::dronecan::bus_load::esc_bus_load;
use valhil_drivers::emulated::escs::EmulatedEscConfig;
use valhil_drivers::emulated::sensors::{EmulatedSensorConfig, bus_load};
use valhil_drivers::esc::{CommandKind, EscDriverConfig};

fn main() -> ExitCode {
    let iterations = match std::env::args().nth(1).map(|a| a.parse()) {
        None => DEFAULT_ITERATIONS,
        Some(Ok(n)) => n,
        Some(Err(_)) => {
            eprintln!("usage: codec_bench [iterations]");
            return ExitCode::FAILURE;
        }
    };
    println!("{}\n", bench_codec(iterations));
    let escs = EmulatedEscConfig::default();
    let rpm = esc_bus_load(&EscDriverConfig::default(), &escs);
    println!("ESC traffic, RPMCommand at 400 Hz:\n{rpm}\n");
    let raw = EscDriverConfig {
        command: CommandKind::Raw,
        ..Default::default()
    };
    println!(
        "ESC traffic, RawCommand at 400 Hz:\n{}\n",
        esc_bus_load(&raw, &escs)
    );
    let sensors = bus_load(&EmulatedSensorConfig::default());
    println!("Sensor traffic:\n{sensors}\n");
    let mut all = rpm;
    all.extend(sensors);
    println!(
        "Everything (RPM commands): {:.0} frames/s, {:.0} bit/s, {:.1}% of 1 Mbit/s",
        all.frames_per_s(),
        all.bits_per_s(),
        all.percent_of_1mbit()
    );
    ExitCode::SUCCESS
}
