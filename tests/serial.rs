//! The link over a serial line (`serial:PORT:BAUD`, the `mavlink` crate's direct-serial
//! transport), against the mock vehicle on the other end of a pseudo-terminal pair made by
//! `socat` — a telemetry radio without the radio. `.ci/run` installs socat and sets
//! `FIELDPILOT_SERIAL_TESTS=1`, which makes this test mandatory; without socat and without the
//! variable it says loudly that it skipped.

use fieldpilot::link::codec::{CommandOutcome, VehicleCommand};
use fieldpilot::link::flavour::Flavour;
use fieldpilot::link::session::{self, LinkConfig};
use fieldpilot::mock::vehicle::{MockVehicle, PositionSource, VehicleConfig};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

fn socat() -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|p| {
        p.to_str()?
            .split(':')
            .map(|d| Path::new(d).join("socat"))
            .find(|p| p.is_file())
    });
    if found.is_none() {
        let why = "socat not found (apt-get install socat)";
        if std::env::var("FIELDPILOT_SERIAL_TESTS").as_deref() == Ok("1") {
            panic!("FIELDPILOT_SERIAL_TESTS=1 but {why}");
        }
        let _ = writeln!(
            std::io::stderr(),
            "\n*** SKIPPED tests/serial.rs (MAVLink over a serial line): {why}. \
             Set FIELDPILOT_SERIAL_TESTS=1 to make it mandatory (CI does). ***\n"
        );
    }
    found
}

struct Killed(std::process::Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_link_flies_over_a_serial_line() {
    let Some(socat) = socat() else { return };
    let dir =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("serial-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (a, b) = (dir.join("vehicle"), dir.join("gcs"));
    // The pty pair: a radio link with both ends plugged in.
    let plug = || {
        let pair = Killed(
            std::process::Command::new(&socat)
                .arg(format!("pty,raw,echo=0,link={}", a.display()))
                .arg(format!("pty,raw,echo=0,link={}", b.display()))
                .stderr(std::process::Stdio::null())
                .spawn()
                .unwrap(),
        );
        let t0 = Instant::now();
        while !(a.exists() && b.exists()) {
            assert!(t0.elapsed() < Duration::from_secs(10), "socat made no ptys");
            std::thread::sleep(Duration::from_millis(20)); // polling the file system: no event
        }
        pair
    };
    let pair = plug();
    let cfg = VehicleConfig {
        position_source: PositionSource::Simulated,
        ..VehicleConfig::new(Flavour::Px4)
    };
    let vehicle_at = format!("serial:{}:57600", a.display());
    let (vehicle, _) = MockVehicle::spawn_address(cfg.clone(), &vehicle_at)
        .await
        .unwrap();
    let cancel = CancellationToken::new();
    let link = session::spawn(
        LinkConfig {
            address: format!("serial:{}:57600", b.display()),
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .unwrap();
    let mut st = link.state.clone();
    tokio::time::timeout(Duration::from_secs(10), async {
        while !st.borrow_and_update().connected {
            st.changed().await.unwrap();
        }
    })
    .await
    .expect("the vehicle detected over the serial line");
    assert_eq!(st.borrow().target.map(|t| t.flavour), Some(Flavour::Px4));
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    tokio::time::timeout(Duration::from_secs(5), async {
        while !st.borrow_and_update().telemetry.armed {
            st.changed().await.unwrap();
        }
    })
    .await
    .expect("armed, as its heartbeat says");
    assert_eq!(
        link.command(VehicleCommand::Disarm { force: false }).await,
        CommandOutcome::Accepted
    );

    // The radio is unplugged (the pty pair goes away, socat removing its links)...
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &pair.0.id().to_string()])
        .status();
    drop(pair);
    vehicle.stop().await;
    tokio::time::timeout(Duration::from_secs(10), async {
        while st.borrow_and_update().connected {
            st.changed().await.unwrap();
        }
    })
    .await
    .expect("the link reported lost");
    // ...and plugged back in: the same device names, the vehicle on its end again. The link
    // reopens its device by itself.
    let _pair = plug();
    let (vehicle, _) = MockVehicle::spawn_address(cfg, &vehicle_at).await.unwrap();
    tokio::time::timeout(Duration::from_secs(20), async {
        while !st.borrow_and_update().connected {
            st.changed().await.unwrap();
        }
    })
    .await
    .expect("the link reopened the serial device");
    assert_eq!(st.borrow().outages, 1);
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted,
        "commands work after the replug"
    );
    cancel.cancel();
    vehicle.stop().await;
}
