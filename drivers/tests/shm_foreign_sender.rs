//! A foreign publisher on the shm bus: raw iceoryx2 samples with any sequence numbers
//! (`u64::MAX` then a small one, steps back, huge jumps) and ever new sender ids. The bus
//! counts the gaps without overflowing and keeps its per-sender table bounded, counting what
//! it evicts.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use valhil_drivers::can::shm::{MAX_SENDERS, ShmBus, ShmSample, ShmService, service_name};
use valhil_drivers::can::{BusOptions, CanBus, CanFrame};

fn opts(tag: &str) -> BusOptions {
    BusOptions::new().service_prefix(format!("valhil-foreign-{}-{tag}/can", std::process::id()))
}

/// Publishes raw samples on bus `name`, as a participant that follows none of the rules.
struct Foreign {
    publisher: iceoryx2::port::publisher::Publisher<ShmService, ShmSample, ()>,
    _service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ShmService, ShmSample, ()>,
    _node: Node<ShmService>,
}

impl Foreign {
    fn new(o: &BusOptions, name: &str) -> Self {
        let mut config = iceoryx2::config::Config::global_config().clone();
        config.global.prefix =
            FileName::new(o.get_shm_file_prefix().unwrap_or("iox2_").as_bytes()).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ShmService>()
            .unwrap();
        let service = node
            .service_builder(
                &ServiceName::new(&service_name(o.get_service_prefix(), name)).unwrap(),
            )
            .publish_subscribe::<ShmSample>()
            .open()
            .expect("open the bus's service");
        let publisher = service.publisher_builder().create().unwrap();
        Self {
            publisher,
            _service: service,
            _node: node,
        }
    }

    fn send(&self, sender_id: u64, sequence: u64) {
        self.publisher
            .send_copy(ShmSample {
                sender_id,
                sequence,
                timestamp_ns: 0,
                frame: CanFrame::new(0x123, &[1]).unwrap(),
            })
            .unwrap();
    }
}

/// Reads `n` frames (the foreign sender notifies nobody: poll with `try_recv`).
fn read(bus: &mut ShmBus, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut got = 0;
    while got < n {
        assert!(Instant::now() < deadline, "{got} of {n} frames arrived");
        match bus.try_recv().unwrap() {
            Some(_) => got += 1,
            None => std::thread::yield_now(),
        }
    }
}

#[test]
fn foreign_sequence_numbers_never_overflow_the_gap_count() {
    let o = opts("seq");
    let mut bus = ShmBus::open("seq", &o).unwrap();
    let foreign = Foreign::new(&o, "seq");
    // u64::MAX - 1, u64::MAX: contiguous; then 3 (0, 1 and 2 missing: 3 lost); back to 1 (a
    // restarted sender: none lost); a jump to 1002 (1000 lost); then 0 again (back: none).
    let seqs = [u64::MAX - 1, u64::MAX, 3, 1, 1002, 0];
    for s in seqs {
        foreign.send(7, s);
    }
    read(&mut bus, seqs.len());
    assert_eq!(bus.stats().overruns, 3 + 1000, "{:?}", bus.stats());
    assert_eq!(bus.stats().rx_frames, seqs.len() as u64);
}

#[test]
fn the_per_sender_table_is_bounded_and_counts_evictions() {
    let o = opts("many").rx_queue(1024);
    let mut bus = ShmBus::open("many", &o).unwrap();
    let foreign = Foreign::new(&o, "many");
    let senders = 3 * MAX_SENDERS as u64;
    for id in 0..senders {
        foreign.send(1000 + id, id * 17);
        // Read as we go, so no buffer overflows.
        read(&mut bus, 1);
    }
    assert_eq!(bus.evicted_senders(), senders - MAX_SENDERS as u64);
    assert_eq!(bus.stats().overruns, 0, "new senders have no gaps");
}
