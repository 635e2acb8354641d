//! Choosing a bus by one string (`vcan0`, `shm:<name>`, `loopback:<name>`) and its options.

use std::fmt;
use std::str::FromStr;

use super::loopback::LoopbackBus;
use super::shm::ShmBus;
use super::socketcan_bus::SocketCanBus;
use super::{AcceptanceFilter, CanBus, CanError};

/// Which bus a spec string names.
///
/// ```
/// use valhil_drivers::can::BusSpec;
/// assert_eq!("vcan0".parse::<BusSpec>().unwrap(), BusSpec::SocketCan("vcan0".into()));
/// assert_eq!("shm:hil".parse::<BusSpec>().unwrap(), BusSpec::Shm("hil".into()));
/// assert_eq!("loopback:t".parse::<BusSpec>().unwrap(), BusSpec::Loopback("t".into()));
/// assert!("shm:".parse::<BusSpec>().is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum BusSpec {
    /// A kernel SocketCAN interface (`vcan0`, `can0`, `slcan0`, ...).
    SocketCan(String),
    /// The iceoryx2 shared-memory bus `shm:<name>`.
    Shm(String),
    /// The in-process loopback hub `loopback:<name>`.
    Loopback(String),
}

/// Why a bus spec string was rejected; the message quotes the string.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "invalid CAN bus spec {spec:?}: {reason} (expected an interface name such as vcan0, shm:<name> or loopback:<name>)"
)]
pub struct BusSpecError {
    /// The rejected string.
    pub spec: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

/// Longest Linux interface name (`IFNAMSIZ` - 1).
const IFNAME_MAX: usize = 15;

fn is_name_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')
}

impl FromStr for BusSpec {
    type Err = BusSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let err = |reason| BusSpecError {
            spec: spec.to_string(),
            reason,
        };
        if let Some(name) = spec.strip_prefix("shm:") {
            if name.is_empty() {
                return Err(err("the shm bus name is empty"));
            }
            if !name.chars().all(is_name_char) {
                return Err(err(
                    "a shm bus name may only contain ASCII letters, digits, '_', '-' and '.'",
                ));
            }
            return Ok(BusSpec::Shm(name.to_string()));
        }
        if let Some(name) = spec.strip_prefix("loopback:") {
            if name.is_empty() {
                return Err(err("the loopback bus name is empty"));
            }
            if name.chars().any(char::is_whitespace) {
                return Err(err("a loopback bus name may not contain whitespace"));
            }
            return Ok(BusSpec::Loopback(name.to_string()));
        }
        if spec.is_empty() {
            return Err(err("the spec is empty"));
        }
        if spec.contains(':') {
            return Err(err("unknown bus kind before ':'"));
        }
        if spec.len() > IFNAME_MAX {
            return Err(err("an interface name has at most 15 bytes"));
        }
        if spec == "." || spec == ".." || !spec.chars().all(is_name_char) {
            return Err(err("not a valid interface name"));
        }
        Ok(BusSpec::SocketCan(spec.to_string()))
    }
}

impl fmt::Display for BusSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusSpec::SocketCan(iface) => write!(f, "{iface}"),
            BusSpec::Shm(name) => write!(f, "shm:{name}"),
            BusSpec::Loopback(name) => write!(f, "loopback:{name}"),
        }
    }
}

impl BusSpec {
    /// Opens the bus this spec names.
    pub fn open(&self, opts: &BusOptions) -> Result<Box<dyn CanBus + Send>, CanError> {
        Ok(match self {
            BusSpec::SocketCan(iface) => {
                Box::new(SocketCanBus::open_filtered(iface, opts.get_filters())?)
            }
            BusSpec::Shm(name) => Box::new(ShmBus::open(name, opts)?),
            BusSpec::Loopback(name) => Box::new(
                LoopbackBus::named(name, opts.get_rx_queue())
                    .participant_filtered(opts.get_filters()),
            ),
        })
    }
}

/// Options of [`open_bus`], built fluently from [`BusOptions::new`] (or `default()`).
///
/// Every participant of one shm bus must use the same `max_participants`; the first one creates
/// the service and later ones must not ask for more.
///
/// ```
/// use valhil_drivers::can::BusOptions;
/// let opts = BusOptions::new().service_prefix("run42/can").rx_queue(1024);
/// assert_eq!(opts.get_service_prefix(), "run42/can");
/// assert_eq!(opts.get_rx_queue(), 1024);
/// assert_eq!(opts.get_max_participants(), 16);
/// ```
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusOptions {
    service_prefix: String,
    rx_queue: usize,
    max_participants: usize,
    shm_file_prefix: Option<String>,
    filters: Vec<AcceptanceFilter>,
}

impl Default for BusOptions {
    fn default() -> Self {
        Self {
            service_prefix: Self::DEFAULT_SERVICE_PREFIX.to_string(),
            rx_queue: Self::DEFAULT_RX_QUEUE,
            max_participants: Self::DEFAULT_MAX_PARTICIPANTS,
            shm_file_prefix: Some(Self::DEFAULT_SHM_FILE_PREFIX.to_string()),
            filters: Vec::new(),
        }
    }
}

impl BusOptions {
    /// Default iceoryx2 service-name prefix: bus `shm:hil` is the service `valhil/can/hil`.
    pub const DEFAULT_SERVICE_PREFIX: &'static str = "valhil/can";
    /// Default receive queue depth in frames (per participant).
    pub const DEFAULT_RX_QUEUE: usize = 512;
    /// Default maximum number of participants of one shm bus.
    pub const DEFAULT_MAX_PARTICIPANTS: usize = 16;
    /// Default prefix of the shm bus's iceoryx2 files: that of valhil run `bus`, so that
    /// `valhil clean` finds and removes what a killed participant left (see [`super::shm`]).
    pub const DEFAULT_SHM_FILE_PREFIX: &'static str = "valhil_bus_";

    /// The defaults: prefix `valhil/can`, 512-frame receive queues, up to 16 participants,
    /// iceoryx2 files prefixed `valhil_bus_`.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the iceoryx2 service-name prefix (use a unique one per run so that two runs on one
    /// machine do not share a bus).
    pub fn service_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.service_prefix = prefix.into();
        self
    }

    /// Sets the receive queue depth in frames; frames arriving at a full queue are dropped and
    /// counted as overruns.
    pub fn rx_queue(mut self, frames: usize) -> Self {
        self.rx_queue = frames;
        self
    }

    /// Sets how many participants one shm bus supports.
    pub fn max_participants(mut self, n: usize) -> Self {
        self.max_participants = n;
        self
    }

    /// Sets the prefix of every file iceoryx2 creates for shm buses (in `/dev/shm` and
    /// `/tmp/iceoryx2`) instead of [`Self::DEFAULT_SHM_FILE_PREFIX`]. Participants only meet when they
    /// use the same file prefix; a distinct one isolates a run completely and makes its files
    /// easy to find. Letters, digits, `_`, `-` and `.` only.
    ///
    /// iceoryx2 keeps one small persistent segment per prefix (`/dev/shm/<prefix>…global_mgmt`,
    /// a node counter) after everything else is removed, so use a stable prefix per purpose;
    /// for per-run isolation prefer [`BusOptions::service_prefix`].
    pub fn shm_file_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.shm_file_prefix = Some(prefix.into());
        self
    }

    /// Receive only the frames that pass one of `filters` (see [`AcceptanceFilter`]; none,
    /// the default, receives everything). Every backend applies them: the kernel for
    /// `socketcan` (`CAN_RAW_FILTER`), the hub for `loopback`, the participant for `shm`.
    ///
    /// ```
    /// use std::time::Duration;
    /// use valhil_drivers::can::{AcceptanceFilter, BusOptions, CanBus, CanFrame, open_bus};
    ///
    /// let all = BusOptions::new();
    /// let only_7 = BusOptions::new().filters([AcceptanceFilter::new(7, 0x1FFF_FFFF)]);
    /// let mut tx = open_bus("loopback:doc-filters", &all).unwrap();
    /// let mut rx = open_bus("loopback:doc-filters", &only_7).unwrap();
    /// for id in [5, 7, 9] {
    ///     tx.send(&CanFrame::new(id, &[]).unwrap()).unwrap();
    /// }
    /// assert_eq!(rx.recv_timeout(Duration::from_secs(1)).unwrap().unwrap().id(), 7);
    /// assert_eq!(rx.try_recv().unwrap(), None);
    /// ```
    pub fn filters(mut self, filters: impl IntoIterator<Item = AcceptanceFilter>) -> Self {
        self.filters = filters.into_iter().collect();
        self
    }

    /// The acceptance filters (empty: every frame is received).
    pub fn get_filters(&self) -> &[AcceptanceFilter] {
        &self.filters
    }

    /// The iceoryx2 file prefix (`None`: iceoryx2's own default, `iox2_`).
    pub fn get_shm_file_prefix(&self) -> Option<&str> {
        self.shm_file_prefix.as_deref()
    }

    /// The service-name prefix.
    pub fn get_service_prefix(&self) -> &str {
        &self.service_prefix
    }

    /// The receive queue depth in frames (at least 1).
    pub fn get_rx_queue(&self) -> usize {
        self.rx_queue.max(1)
    }

    /// The maximum number of participants of one shm bus (at least 1).
    pub fn get_max_participants(&self) -> usize {
        self.max_participants.max(1)
    }
}

/// Opens the bus named by `spec`: an interface name (`vcan0`, `can0`, ...) opens SocketCAN,
/// `shm:<name>` the iceoryx2 shared-memory bus, `loopback:<name>` an in-process hub.
///
/// ```
/// use std::time::Duration;
/// use valhil_drivers::can::{BusOptions, CanFrame, open_bus};
///
/// let opts = BusOptions::new();
/// let mut a = open_bus("loopback:doc-open", &opts).unwrap();
/// let mut b = open_bus("loopback:doc-open", &opts).unwrap();
/// a.send(&CanFrame::new(7, &[1]).unwrap()).unwrap();
/// assert_eq!(b.recv_timeout(Duration::from_secs(1)).unwrap().unwrap().id(), 7);
///
/// let err = open_bus("bogus:x", &opts).err().unwrap();
/// assert!(err.to_string().contains("\"bogus:x\""));
/// ```
pub fn open_bus(spec: &str, opts: &BusOptions) -> Result<Box<dyn CanBus + Send>, CanError> {
    let parsed: BusSpec = spec
        .parse()
        .map_err(|e: BusSpecError| CanError::Transport {
            bus: spec.to_string(),
            what: e.to_string(),
        })?;
    parsed.open(opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_displays_every_kind() {
        for s in [
            "vcan0",
            "can1",
            "slcan0",
            "shm:hil",
            "shm:a.b-c_d",
            "loopback:x y",
        ] {
            match s.parse::<BusSpec>() {
                Ok(spec) => assert_eq!(spec.to_string(), s),
                Err(e) => assert!(s.contains(' '), "{s}: {e}"),
            }
        }
        assert_eq!(
            "loopback:t1".parse::<BusSpec>(),
            Ok(BusSpec::Loopback("t1".into()))
        );
    }

    #[test]
    fn rejects_bad_specs_naming_them() {
        for bad in [
            "",
            "shm:",
            "shm:a/b",
            "loopback:",
            "tcp:1",
            "averyveryverylongname0",
            "vcan 0",
            "..",
        ] {
            let e = bad.parse::<BusSpec>().unwrap_err();
            assert_eq!(e.spec, bad);
            assert!(e.to_string().contains(&format!("{bad:?}")), "{e}");
        }
    }

    #[test]
    fn interface_specs_open_socketcan() {
        let opts = BusOptions::new();
        if crate::can::socketcan_bus::kernel_has_can() {
            let e = open_bus("valhilnodev0", &opts).err().unwrap();
            assert!(matches!(e, CanError::NoSuchDevice { .. }), "{e:?}");
        } else {
            let e = open_bus("vcan0", &opts).err().unwrap();
            assert!(
                matches!(e, CanError::NoKernelCan { ref iface } if iface == "vcan0"),
                "{e:?}"
            );
        }
    }

    #[test]
    fn options_clamp_to_one() {
        let o = BusOptions::new().rx_queue(0).max_participants(0);
        assert_eq!(o.get_rx_queue(), 1);
        assert_eq!(o.get_max_participants(), 1);
    }
}
