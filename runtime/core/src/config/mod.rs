//! The valhil configuration file: one TOML format for experiments and runs.
//!
//! Every key is optional: a file lists only what it changes, and each table is merged key by
//! key over the defaults (so `[control.val.roll] kp = 3.0` keeps the default `kd`). Unknown
//! keys are rejected, and every error names the file and the key.
//!
//! ```
//! use valhil_core::config::Config;
//! let c = Config::from_toml_str("[plant]\nmass_kg = 3.0\n[control.val.roll]\nkp = 3.0\n", "inline").unwrap();
//! assert_eq!(c.plant.mass_kg, 3.0);
//! assert_eq!(c.control.val.roll.kp, 3.0);
//! assert_eq!(c.control.val.roll.kd, Config::default().control.val.roll.kd);
//! let err = Config::from_toml_str("[plant]\nmas_kg = 3.0\n", "inline").unwrap_err();
//! assert!(err.to_string().contains("mas_kg"));
//! ```

pub mod bounds;
mod convert;
mod loader;
mod sections;

pub use convert::{controller_airframe, vehicle_constants};
pub use loader::ConfigFileError;
pub use sections::*;

#[cfg(test)]
mod tests {
    use super::*;

    use valhil_plant::params::Airframe;

    /// `deploy/`, from the directory cargo runs the test for (a binary reused from a shared
    /// target dir that another clone built must read this clone's files), else the one it was
    /// built in.
    fn deploy_dir() -> std::path::PathBuf {
        std::env::var_os("CARGO_MANIFEST_DIR")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")))
            .join("../../deploy")
    }

    #[test]
    fn shipped_config_parses_and_equals_defaults() {
        let path = deploy_dir().join("valhil.toml");
        let c = Config::load(&path).unwrap();
        assert_eq!(
            c,
            Config::default(),
            "deploy/valhil.toml drifted from the defaults"
        );
    }

    #[test]
    fn shipped_run_configs_parse_and_say_what_they_promise() {
        let dir = deploy_dir();
        let sim = Config::load(&dir.join("sim.toml")).unwrap();
        assert!(sim.run.bus.starts_with("shm:") && sim.run.auto_arm && sim.run.simulated_plant);
        let bench = Config::load(&dir.join("bench.toml")).unwrap();
        assert_eq!(bench.run.bus, "vcan0");
        let hw = Config::load(&dir.join("hardware.toml")).unwrap();
        assert_eq!(hw.run.bus, "can0");
        assert!(!hw.run.simulated_plant && !hw.run.auto_arm);
        assert_eq!(hw.run.tic.ports.len(), 4);
    }

    #[test]
    fn errors_name_file_and_key() {
        let e = Config::from_toml_str("[control.val.roll]\nkp = -1.0\n", "x.toml").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("x.toml") && msg.contains("control.val.roll.kp"),
            "{msg}"
        );
        let e = Config::from_toml_str("[mission]\nwaypoints_m = 3\n", "y.toml").unwrap_err();
        assert!(e.to_string().contains("y.toml"), "{e}");
        let e = Config::from_toml_str("[sim]\ndt_s = 0\n", "z.toml").unwrap_err();
        assert!(e.to_string().contains("sim.dt_s"), "{e}");
        let e = Config::from_toml_str("[nope]\n", "w.toml").unwrap_err();
        assert!(e.to_string().contains("nope"), "{e}");
    }

    #[test]
    fn run_section_is_checked() {
        let e = Config::from_toml_str(
            "[run]\nauto_arm = true\nsimulated_plant = false\n",
            "h.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("run.auto_arm"), "{e}");
        let e = Config::from_toml_str("[run]\nauto_arm = true\nbus = \"can0\"\n", "h.toml")
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("run.auto_arm") && msg.contains("run.bus") && msg.contains("valhil arm"),
            "{msg}"
        );
        Config::from_toml_str("[run]\nauto_arm = false\nbus = \"can0\"\n", "h.toml").unwrap();
        Config::from_toml_str("[run]\nauto_arm = true\nbus = \"vcan1\"\n", "h.toml").unwrap();
        let e = Config::from_toml_str("[run.tic]\nports = [\"a\", \"b\"]\n", "h.toml").unwrap_err();
        assert!(e.to_string().contains("run.tic.ports"), "{e}");
        let e = Config::from_toml_str("[run]\nprefix = \"a/b\"\n", "h.toml").unwrap_err();
        assert!(e.to_string().contains("run.prefix"), "{e}");
        let c = Config::from_toml_str("[run]\nairframe = \"standard\"\n", "h.toml").unwrap();
        assert_eq!(c.run.airframe, Airframe::Standard);
    }

    #[test]
    fn realtime_settings_are_checked_per_node() {
        let c = Config::from_toml_str(
            "[run.realtime.control]\nsched_fifo_priority = 80\ncpu_affinity = [1]\n",
            "rt.toml",
        )
        .unwrap();
        assert_eq!(c.run.realtime.control.sched_fifo_priority, Some(80));
        assert!(c.run.realtime.plant.is_off());
        let e = Config::from_toml_str(
            "[run.realtime.control]\nsched_fifo_priority = 150\n",
            "rt.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("run.realtime.control"), "{e}");
    }

    #[test]
    fn arrays_replace_rather_than_merge() {
        let c = Config::from_toml_str("[mission]\nwaypoints_m = [[0.0, 0.0], [1.0, 0.0]]\n", "t")
            .unwrap();
        assert_eq!(c.mission.waypoints_m.len(), 2);
    }
}
