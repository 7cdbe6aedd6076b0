//! The `fieldpilot` command line: a thin shell over the library.

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use fieldpilot::control::ControllerKind;
use fieldpilot::sim::batch::{batch, batch_table};
use fieldpilot::sim::config::SimConfig;
use fieldpilot::sim::report::{compare_table, write_outputs, RunJson};
use fieldpilot::sim::{self, PlantKind, Scenario, ScenarioKind};
use std::path::PathBuf;

/// Prints a line to stdout. A closed pipe (`fieldpilot sim --json | head`) is not an error worth
/// a panic: the rest of the output is simply dropped.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, $($arg)*).and_then(|_| out.flush());
    }};
}
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "fieldpilot",
    version,
    about = "Fly drones in a motion-capture lab with the ePFC"
)]
struct Cli {
    /// Default: `run` on the built-in demo configuration.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the daemon (the default): mocap in, ePFC, MAVLink out, HTTP API.
    Run(RunArgs),
    /// Summarise a flight log (CSV from `run`) and plot it; a recording (`.mcap`): each of its
    /// flights, exported as flight logs beside it.
    Report {
        /// The flight log, or a recording.
        log: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Identify each axis group's velocity loop (a lag with dead time and gain) from a flight
    /// log, or from each flight of a recording (`.mcap`), with a plot of measured against
    /// modelled; exit 2 when no group could be identified.
    Identify {
        /// The flight log, or a recording.
        log: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Derive epfc-safe gains from a flight log's identified horizontal response (or each
    /// flight of a recording) and print them as a configuration snippet for that vehicle;
    /// exit 2 when the log supports no gains.
    Tune {
        /// The flight log, or a recording.
        log: PathBuf,
        /// Print JSON (the model, the gains and their margins, the snippet) instead.
        #[arg(long)]
        json: bool,
    },
    /// Validate a daemon configuration file.
    Config {
        #[command(subcommand)]
        what: ConfigCommand,
    },
    /// Simulate a scenario (no hardware, no network) and report the paper's metrics.
    Sim(SimArgs),
    /// Run a mock lab: a NatNet server (like Motive) streaming a simulated flight's bodies, and
    /// optionally a fieldpilot-json emitter.
    Mock(MockArgs),
    /// Export a session recording (MCAP) for other tools.
    Export {
        #[command(subcommand)]
        what: ExportCommand,
    },
    /// Session recordings: what one holds, or recover one cut short.
    Record {
        #[command(subcommand)]
        what: RecordCommand,
    },
    /// Run a recording's mocap through the decoders and its control steps through the
    /// controller again, and compare each command with the recorded one (exit 1 on a
    /// difference); with --set, the same inputs through a changed configuration; with --plant,
    /// the loop closed on a simulated vehicle from the recorded start.
    Replay {
        /// The recording.
        file: PathBuf,
        /// Change the configuration first: KEY=VALUE, a dotted path
        /// (`vehicles.drone1.gains.lambda1=1.5`, `vehicles.*.limits.max_speed_xy=1.0`).
        #[arg(long, value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Fly each vehicle on this simulator plant instead (from each flown segment's recorded
        /// start; targets and obstacles move as recorded) and compare the two flights.
        #[arg(long, value_enum)]
        plant: Option<PlantArg>,
        /// A `fieldpilot sim` configuration whose `[plant]` the vehicles fly (its kind unless
        /// --plant).
        #[arg(long, value_name = "FILE")]
        plant_config: Option<PathBuf>,
        /// With --plant: write each vehicle's top view (SVG) and trace (CSV) into this directory.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Ask a running daemon's `/api/v1/health`; exit 0 if it answers ok (container health checks).
    Health {
        /// The daemon's API address.
        #[arg(long, default_value = "127.0.0.1:8080")]
        api: String,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 3.0)]
        timeout: f64,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum UpAxisArg {
    Y,
    Z,
}

#[derive(clap::Args)]
struct MockArgs {
    /// The rig's NatNet command address (clients send NAT_CONNECT here), e.g. 127.0.0.1:1510.
    #[arg(long, value_name = "ADDR")]
    natnet: Option<std::net::SocketAddr>,
    /// The rig's NatNet data port: unicast frames are sent from it, multicast frames to it, and
    /// SERVERINFO advertises it (Motive: 1511; 0 picks a free one, unicast only).
    #[arg(long, value_name = "PORT", default_value_t = 1511)]
    natnet_data_port: u16,
    /// Stream NatNet frames to this multicast group (e.g. 239.255.42.99), as Motive's default
    /// Multicast transmission type does, instead of unicast to each connected client.
    #[arg(long, value_name = "GROUP")]
    natnet_multicast: Option<std::net::Ipv4Addr>,
    /// The NatNet bitstream version to stream (3.0, 3.1, 4.0, 4.1).
    #[arg(long, value_name = "X.Y", default_value = "4.1")]
    natnet_version: String,
    /// Also send fieldpilot-json datagrams to this address.
    #[arg(long, value_name = "ADDR")]
    json_to: Option<std::net::SocketAddr>,
    /// Also serve the bodies as a Qualisys QTM real-time server on this TCP address (QTM:
    /// 22223; port 0 picks one and prints it).
    #[arg(long, value_name = "ADDR")]
    qtm: Option<std::net::SocketAddr>,
    /// Also serve the bodies as a VRPN server on this address, one tracker per body (VRPN:
    /// 3883; port 0 picks one and prints it).
    #[arg(long, value_name = "ADDR")]
    vrpn: Option<std::net::SocketAddr>,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 120.0)]
    rate: f64,
    /// The mocap axes the rigs stream in (default: y up for NatNet and VRPN, as Motive; z up
    /// for QTM, as Qualisys).
    #[arg(long, value_enum)]
    up_axis: Option<UpAxisArg>,
    /// Position noise, m.
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Latency from exposure to transmission, s.
    #[arg(long, default_value_t = 0.0)]
    latency: f64,
    /// The flight the simulated drone replays.
    #[arg(long, value_enum, default_value = "paper")]
    scenario: ScenarioArg,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Mock vehicles' MAVLink endpoint (mavlink crate syntax): `udpin:127.0.0.1:14540` waits for
    /// a ground station (port 0 picks one and prints it), `udpout:127.0.0.1:14550` sends to one.
    #[arg(long, value_name = "ADDR")]
    mavlink: Option<String>,
    /// The autopilot the mock vehicles behave like.
    #[arg(long, value_enum, default_value = "px4")]
    flavour: FlavourArg,
    /// System id of the first vehicle.
    #[arg(long, default_value_t = 1)]
    system_id: u8,
    /// Number of vehicles (consecutive ports; consecutive system ids from `--system-id`, which
    /// start again at `--system-id` after 255: a MAVLink network holds 255 systems, and each
    /// vehicle here has its own port). Up to 1000.
    #[arg(long, default_value_t = 1)]
    vehicles: u16,
    /// Every vehicle uses the one `--mavlink` address (consecutive system ids, one port): with
    /// `udpout`, drones that all report to one ground-station port, or to a router in front of
    /// the swarm.
    #[arg(long)]
    shared_port: bool,
    /// Where the vehicles' position estimate comes from.
    #[arg(long, value_enum, default_value = "simulated")]
    position_source: PositionSourceArg,
    /// The vehicles' plant, one of the simulator's (default: the quadrotor, or the kind in
    /// --plant-config).
    #[arg(long, value_enum)]
    plant: Option<PlantArg>,
    /// A `fieldpilot sim` configuration whose `[plant]` the vehicles fly (e.g. a lag plant's
    /// `tau_s`, `delay_s` and `gain`).
    #[arg(long, value_name = "FILE")]
    plant_config: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum FlavourArg {
    Px4,
    Ardupilot,
}

#[derive(Clone, Copy, ValueEnum)]
enum PositionSourceArg {
    Simulated,
    External,
}

/// The mock vehicles' plant: `--plant-config`'s `[plant]` (its kind unless `--plant`), else the
/// quadrotor or `--plant`'s kind with the simulator's defaults.
fn mock_plant(args: &MockArgs) -> anyhow::Result<fieldpilot::sim::plant::PlantParams> {
    plant_of(args.plant, args.plant_config.as_deref(), || {
        fieldpilot::mock::vehicle::VehicleConfig::new(fieldpilot::link::flavour::Flavour::Px4).plant
    })
    .map_err(|e| anyhow::anyhow!("the mock's plant: {e}"))
}

/// A plant from `--plant-config`'s `[plant]` (its kind unless `--plant`), else `default`'s with
/// `--plant`'s kind.
fn plant_of(
    kind: Option<PlantArg>,
    config: Option<&std::path::Path>,
    default: impl FnOnce() -> fieldpilot::sim::plant::PlantParams,
) -> anyhow::Result<fieldpilot::sim::plant::PlantParams> {
    let mut p = match config {
        Some(path) => SimConfig::load(path)?.plant,
        None => default(),
    };
    if let Some(k) = kind {
        p.kind = match k {
            PlantArg::Lag => PlantKind::Lag,
            PlantArg::Ardrone => PlantKind::Ardrone,
            PlantArg::Quadrotor => PlantKind::Quadrotor,
        };
    }
    p.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(p)
}

/// The address of vehicle `i` of `--vehicles`: the same host, port + i.
fn nth_address(base: &str, i: u16) -> anyhow::Result<String> {
    if i == 0 {
        return Ok(base.to_string());
    }
    let (head, port) = base
        .rsplit_once(':')
        .ok_or_else(|| anyhow::anyhow!("--mavlink {base}: expected KIND:HOST:PORT"))?;
    let port: u16 = port
        .parse()
        .map_err(|_| anyhow::anyhow!("--mavlink {base}: bad port"))?;
    if port == 0 {
        return Ok(base.to_string());
    }
    let p = port
        .checked_add(i)
        .ok_or_else(|| anyhow::anyhow!("--mavlink {base}: port range overflows"))?;
    Ok(format!("{head}:{p}"))
}

/// What `fieldpilot mock`'s arguments allow: the NatNet version asked for and how many system
/// ids there are from `--system-id` to 255.
fn check_mock_args(args: &MockArgs) -> anyhow::Result<(fieldpilot::mocap::natnet::Version, u16)> {
    if args.natnet.is_none()
        && args.json_to.is_none()
        && args.mavlink.is_none()
        && args.qtm.is_none()
        && args.vrpn.is_none()
    {
        anyhow::bail!("nothing to run: give --mavlink ADDR, --natnet ADDR, --qtm ADDR, --vrpn ADDR and/or --json-to ADDR");
    }
    if args.shared_port
        && args
            .mavlink
            .as_deref()
            .is_some_and(|m| m.starts_with("udpin:"))
        && args.vehicles > 1
    {
        anyhow::bail!(
            "--shared-port: with udpout (several mock vehicles cannot listen on one port)"
        );
    }
    if args.system_id == 0 {
        anyhow::bail!("--system-id: 1 to 255 (0 is the broadcast id)");
    }
    let ids = 256 - u16::from(args.system_id);
    if args.vehicles == 0 || args.vehicles > 1000 {
        anyhow::bail!("--vehicles: 1 to 1000");
    }
    if args.shared_port && args.vehicles > ids {
        anyhow::bail!(
            "--vehicles: at most {ids} on one --shared-port (system ids {} to 255)",
            args.system_id
        );
    }
    let version = args
        .natnet_version
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--natnet-version: {e}"))?;
    for (name, v) in [
        ("--rate", args.rate),
        ("--noise", args.noise),
        ("--latency", args.latency),
    ] {
        if !v.is_finite() || v < 0.0 {
            anyhow::bail!("{name}: must be a finite number ≥ 0, got {v}");
        }
    }
    if !(1.0..=1000.0).contains(&args.rate) {
        anyhow::bail!("--rate: must be 1 to 1000 Hz, got {}", args.rate);
    }
    Ok((version, ids))
}

/// The mock rig's axes: `--up-axis`, or the rig's own convention.
fn mock_axes(
    arg: Option<UpAxisArg>,
    default: fieldpilot::geometry::UpAxis,
) -> fieldpilot::geometry::AxisMap {
    use fieldpilot::geometry::{AxisMap, UpAxis};
    AxisMap {
        up: match arg {
            Some(UpAxisArg::Y) => UpAxis::Y,
            Some(UpAxisArg::Z) => UpAxis::Z,
            None => default,
        },
        yaw_offset: 0.0,
    }
}

fn up_name(m: fieldpilot::geometry::AxisMap) -> &'static str {
    if m.up == fieldpilot::geometry::UpAxis::Y {
        "y"
    } else {
        "z"
    }
}

/// `--natnet`: the NatNet rig.
async fn start_natnet_rig(
    args: &MockArgs,
    version: fieldpilot::mocap::natnet::Version,
    first: Vec<fieldpilot::mock::rig::RigBody>,
) -> anyhow::Result<Option<fieldpilot::mock::rig::Rig>> {
    use fieldpilot::mock::rig::{Rig, RigConfig};
    let Some(addr) = args.natnet else {
        return Ok(None);
    };
    let map = mock_axes(args.up_axis, fieldpilot::geometry::UpAxis::Y);
    let rig = Rig::spawn(
        RigConfig {
            bind: addr,
            data_port: args.natnet_data_port,
            multicast: args.natnet_multicast,
            version,
            rate_hz: args.rate,
            map,
            noise_m: args.noise,
            latency_s: args.latency,
            ..RigConfig::default()
        },
        first,
    )
    .await
    .with_context(|| format!("binding the NatNet rig to {addr}"))?;
    say!(
        "mock rig: NatNet {version} on {} ({}) at {} Hz ({}-up); bodies {}, target (id 2), obstacles from id 10",
        rig.addr,
        match args.natnet_multicast {
            Some(g) => format!("multicast to {g}:{}", rig.data_port),
            None => format!("unicast from data port {}", rig.data_port),
        },
        args.rate,
        up_name(map),
        if args.mavlink.is_some() { "drone1… (the mock vehicles, ids 100…)" } else { "drone1 (id 1, a replayed flight)" }
    );
    Ok(Some(rig))
}

/// `--mavlink`: the mock vehicles, one port each from the address given (or all on it with
/// `--shared-port`), system ids from `--system-id` starting again after 255.
async fn start_mock_vehicles(
    args: &MockArgs,
    ids: u16,
) -> anyhow::Result<Vec<fieldpilot::mock::vehicle::MockVehicle>> {
    use fieldpilot::link::flavour::Flavour;
    use fieldpilot::mock::vehicle::{MockVehicle, PositionSource, VehicleConfig};
    let mut vehicles = Vec::new();
    let Some(base) = &args.mavlink else {
        return Ok(vehicles);
    };
    let plant = mock_plant(args)?;
    // One physics clock for all of them.
    let fleet = fieldpilot::mock::vehicle::Fleet::new();
    for i in 0..args.vehicles {
        let address = if args.shared_port {
            base.clone()
        } else {
            nth_address(base, i)?
        };
        let cfg = VehicleConfig {
            // In range: `i % ids` < 256 − system_id.
            system_id: args.system_id + (i % ids) as u8,
            position_source: match args.position_source {
                PositionSourceArg::Simulated => PositionSource::Simulated,
                PositionSourceArg::External => PositionSource::External,
            },
            start: fieldpilot::geometry::Vec3::new(0.0, f64::from(i), 0.0),
            plant,
            ..VehicleConfig::new(match args.flavour {
                FlavourArg::Px4 => Flavour::Px4,
                FlavourArg::Ardupilot => Flavour::Ardupilot,
            })
        };
        let flavour = cfg.flavour.name();
        let sysid = cfg.system_id;
        let (v, local) = MockVehicle::spawn_address_in(Some(&fleet), cfg, &address)
            .await
            .with_context(|| format!("starting the mock vehicle on {address}"))?;
        match local {
            Some(a) => say!("mock vehicle {sysid} ({flavour}): MAVLink udpin {a}"),
            None => say!("mock vehicle {sysid} ({flavour}): MAVLink {address}"),
        }
        vehicles.push(v);
    }
    Ok(vehicles)
}

/// `--qtm` and `--vrpn`: the mock QTM and VRPN servers, serving the bodies of `rx`.
async fn start_mock_servers(
    args: &MockArgs,
    rx: &tokio::sync::watch::Receiver<Vec<fieldpilot::mock::rig::RigBody>>,
    cancel: &tokio_util::sync::CancellationToken,
) -> anyhow::Result<()> {
    use fieldpilot::geometry::UpAxis;
    if let Some(addr) = args.qtm {
        let m = mock_axes(args.up_axis, UpAxis::Z);
        let s = fieldpilot::mock::qtm_server::QtmServer::spawn(
            addr,
            args.rate,
            m,
            rx.clone(),
            cancel.clone(),
        )
        .await
        .with_context(|| format!("binding the QTM server to {addr}"))?;
        say!(
            "mock rig: QTM RT on {} at {} Hz ({}-up, mm, 6D/6DRes over TCP or UDP)",
            s.addr,
            args.rate,
            up_name(m)
        );
    }
    if let Some(addr) = args.vrpn {
        let m = mock_axes(args.up_axis, UpAxis::Y);
        let s = fieldpilot::mock::vrpn_server::VrpnServer::spawn(
            addr,
            args.rate,
            m,
            rx.clone(),
            cancel.clone(),
        )
        .await
        .with_context(|| format!("binding the VRPN server to {addr}"))?;
        say!(
            "mock rig: VRPN on {} at {} Hz ({}-up, one tracker per body, sensor 0)",
            s.addr,
            args.rate,
            up_name(m)
        );
    }
    Ok(())
}

/// The bodies of one instant: the replayed lab, the mock vehicles in place of its drone.
fn mock_bodies(
    lab: &fieldpilot::mock::lab::ReplayLab,
    vehicles: &[fieldpilot::mock::vehicle::MockVehicle],
    t: f64,
) -> Vec<fieldpilot::mock::rig::RigBody> {
    let mut bodies = lab.bodies_at(t);
    if !vehicles.is_empty() {
        // The mock vehicles replace the replayed drone.
        bodies.retain(|b| b.id != fieldpilot::mock::lab::DRONE_ID);
        for (i, v) in vehicles.iter().enumerate() {
            let s = v.state.borrow().clone();
            bodies.push(fieldpilot::mock::rig::RigBody {
                id: 100 + i as i32,
                name: format!("drone{}", i + 1),
                pos: s.pos,
                att: s.att,
                tracked: true,
            });
        }
    }
    bodies
}

fn run_mock(args: MockArgs) -> anyhow::Result<()> {
    use fieldpilot::mock::lab::ReplayLab;
    use fieldpilot::mock::rig::run_json_emitter;
    let (version, ids) = check_mock_args(&args)?;
    let cfg = SimConfig::default();
    let scenario = Scenario::build(scenario_kind(args.scenario), &cfg.scenario);
    let lab = ReplayLab::new(&cfg, scenario);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let cancel = tokio_util::sync::CancellationToken::new();
        let start = tokio::time::Instant::now();
        let (tx, rx) = tokio::sync::watch::channel(lab.bodies_at(0.0));
        let rig = start_natnet_rig(&args, version, lab.bodies_at(0.0)).await?;
        let vehicles = start_mock_vehicles(&args, ids).await?;
        start_mock_servers(&args, &rx, &cancel).await?;
        let emitter = args.json_to.map(|to| {
            say!("mock rig: fieldpilot-json to {to} at {} Hz (axes ned)", args.rate);
            tokio::spawn(run_json_emitter(to, args.rate, rx, cancel.clone()))
        });
        let mut tick = tokio::time::interval(std::time::Duration::from_secs_f64(1.0 / args.rate));
        let stop_at = args.duration.map(|d| start + std::time::Duration::from_secs_f64(d.max(0.0)));
        // Ctrl-C or SIGTERM (`docker compose stop`, systemd) stops it cleanly.
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                _ = async { match stop_at { Some(t) => tokio::time::sleep_until(t).await, None => std::future::pending().await } } => break,
                _ = tick.tick() => {
                    let bodies = mock_bodies(&lab, &vehicles, start.elapsed().as_secs_f64());
                    if let Some(r) = &rig {
                        r.set_bodies(bodies.clone());
                    }
                    tx.send_replace(bodies);
                }
            }
        }
        cancel.cancel();
        if let Some(e) = emitter {
            let _ = e.await;
        }
        if let Some(r) = rig {
            say!("mock rig: stopped after {} frames", r.frames_sent());
            r.stop().await;
        }
        if !vehicles.is_empty() {
            let got: Vec<u64> = vehicles.iter().map(|v| v.state.borrow().setpoints_received).collect();
            say!(
                "mock vehicles: {} setpoints received in all, per vehicle min {} max {}",
                got.iter().sum::<u64>(),
                got.iter().min().unwrap_or(&0),
                got.iter().max().unwrap_or(&0)
            );
        }
        for v in vehicles {
            v.stop().await;
        }
        Ok::<(), anyhow::Error>(())
    })
}

/// `fieldpilot health`: one HTTP/1.1 GET of `/api/v1/health`, no client library needed.
fn check_health(api: &str, timeout_s: f64) -> anyhow::Result<()> {
    use std::io::{Read, Write};
    use std::net::ToSocketAddrs;
    let t = std::time::Duration::from_secs_f64(timeout_s.clamp(0.1, 60.0));
    let addr = api
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_socket_addrs()
        .with_context(|| format!("resolving {api}"))?
        .next()
        .with_context(|| format!("{api} resolves to no address"))?;
    let mut s = std::net::TcpStream::connect_timeout(&addr, t)
        .with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(t))?;
    s.set_write_timeout(Some(t))?;
    write!(
        s,
        "GET /api/v1/health HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )?;
    let mut resp = Vec::new();
    s.take(64 * 1024).read_to_end(&mut resp)?;
    let resp = String::from_utf8_lossy(&resp);
    let status = resp.split_whitespace().nth(1).unwrap_or("");
    let body = resp.split("\r\n\r\n").nth(1).unwrap_or("");
    let ok = serde_json::from_str::<serde_json::Value>(body).is_ok_and(|v| v["status"] == "ok");
    if status == "200" && ok {
        say!("{addr}: ok");
        Ok(())
    } else {
        anyhow::bail!("{addr} answered {status}: {body}")
    }
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Parse and validate FILE; exit 1 with the offending key if it is wrong.
    Check { file: PathBuf },
}

#[derive(Subcommand)]
enum ExportCommand {
    /// One MAVLink telemetry log per vehicle (`STEM-VEHICLE.tlog`): pymavlink, MAVExplorer,
    /// UAV Log Viewer and QGroundControl open it.
    Tlog {
        /// The recording.
        file: PathBuf,
        /// Write the tlogs here (default: beside the recording).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// One flight log per flight of each vehicle (`VEHICLE-UNIXTIME.csv` and `.json`, as
    /// `log_dir` writes them): `fieldpilot report` reads them.
    Csv {
        /// The recording.
        file: PathBuf,
        /// Write the logs here (default: beside the recording).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum RecordCommand {
    /// Its channels with their message counts, its time span, and whether it is complete.
    Info {
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Rewrite a recording cut short (a `kill -9`, a full disk) up to its last complete chunk
    /// as a whole file, with its indexes and summary.
    Recover {
        file: PathBuf,
        /// The recovered file (default: FILE with `-recovered.mcap`).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
}

#[derive(clap::Args, Default)]
struct RunArgs {
    /// Daemon configuration (TOML). Without it: the built-in demo (an in-process mock lab).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Override the API address (api.listen).
    #[arg(long, value_name = "ADDR")]
    listen: Option<std::net::SocketAddr>,
    /// Write flight logs into this directory (log_dir).
    #[arg(long, value_name = "DIR")]
    log_dir: Option<PathBuf>,
    /// Also write each vehicle's MAVLink live into a tlog beside the recording (record.tlog).
    #[arg(long)]
    tlog: bool,
}

/// A flight log, or each flight of a recording as the flight log `export csv` writes beside it.
fn flight_logs_of(log: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    if log.extension().is_some_and(|e| e == "mcap") {
        export_csv(log, None)
    } else {
        Ok(vec![log.to_path_buf()])
    }
}

fn run_tune(log: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let logs = flight_logs_of(log)?;
    let mut any = false;
    for l in &logs {
        // A flight log is named VEHICLE-TAKEOFFTIME.csv.
        let vehicle = l
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.rsplit_once('-'))
            .map_or("VEHICLE", |(v, _)| v)
            .to_string();
        let groups = fieldpilot::tune::identify_log(l)?;
        let h = groups.iter().find(|g| g.group == "horizontal");
        let id = h.map(|g| &g.identified);
        let model = id.and_then(|i| i.model);
        let period = id.map_or(0.0, |i| i.excitation.period_s);
        let tuned = model.and_then(|m| fieldpilot::tune::gains::derive(&m, period));
        // The flown configuration, from the log's metadata beside it.
        let meta: serde_json::Value = std::fs::read_to_string(l.with_extension("json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        let flown = &meta["config"]["vehicle"];
        let snippet = match (model, tuned) {
            (Some(m), Some(t)) => Some(fieldpilot::tune::gains::snippet(
                &vehicle,
                &m,
                &t,
                &flown["gains"],
                &flown["safe"],
            )),
            _ => None,
        };
        let why = match (model, tuned) {
            (None, _) => id.and_then(|i| i.refused.clone()),
            (Some(_), None) => Some("no λ1 of at least 0.3 keeps a 60° phase margin and a gain margin of 2 with this dead time".into()),
            _ => None,
        };
        any |= snippet.is_some();
        if json {
            say!(
                "{}",
                serde_json::json!({"log": l, "vehicle": vehicle, "model": model, "gains": tuned, "snippet": snippet, "refused": why})
            );
        } else {
            match &snippet {
                Some(s) => say!("# from {}\n{s}", l.display()),
                None => say!("# {}: no gains: {}", l.display(), why.unwrap_or_default()),
            }
        }
    }
    if !any {
        std::process::exit(2);
    }
    Ok(())
}

fn run_identify(log: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let logs = flight_logs_of(log)?;
    let mut any = false;
    for l in &logs {
        let groups = fieldpilot::tune::identify_log(l)?;
        any |= groups.iter().any(|g| g.identified.model.is_some());
        if json {
            say!("{}", serde_json::json!({"log": l, "groups": groups}));
            continue;
        }
        say!("flight log {}:", l.display());
        for g in &groups {
            let x = &g.identified.excitation;
            let data = format!(
                "{} samples over {:.1} s every {:.4} s, setpoints {:.3} to {:.3} (σ {:.3})",
                x.samples, x.duration_s, x.period_s, x.setpoint_min, x.setpoint_max, x.setpoint_std
            );
            match (&g.identified.model, &g.identified.refused) {
                (Some(m), _) => say!(
                    "  {:<10} τ {:.3} s, dead time {:.3} s, gain {:.3}, fit {:.1} % ({data}); plot {}",
                    g.group,
                    m.tau_s,
                    m.dead_time_s,
                    m.gain,
                    m.fit_pct,
                    g.plot.as_ref().map_or(String::new(), |p| p.display().to_string())
                ),
                (None, why) => say!(
                    "  {:<10} not identified: {} ({data})",
                    g.group,
                    why.as_deref().unwrap_or("")
                ),
            }
        }
    }
    if !any {
        std::process::exit(2);
    }
    Ok(())
}

fn run_report(log: &std::path::Path, json: bool) -> anyhow::Result<()> {
    if log.extension().is_some_and(|e| e == "mcap") {
        // A recording: each of its flights as the flight log `export csv` writes beside it.
        for csv in export_csv(log, None)? {
            run_report(&csv, json)?;
        }
        return Ok(());
    }
    let (r, track) = fieldpilot::flightlog::report(log).map_err(|e| anyhow::anyhow!(e))?;
    let svg = fieldpilot::flightlog::plot(log, &track)?;
    let error_svg = fieldpilot::flightlog::plot_error(log, &track)?;
    if json {
        say!("{}", serde_json::to_string(&r)?);
    } else {
        let f = |v: Option<f64>| v.map_or_else(|| "—".to_string(), |x| format!("{x:.3}"));
        say!(
            "flight log {}: {} rows, {:.1} s",
            log.display(),
            r.rows,
            r.duration_s
        );
        for (m, d) in &r.modes {
            say!("  {m:<12} {d:>7.1} s");
        }
        say!(
            "  goal error (hovering/tracking) rms / max m: {} / {}",
            f(r.goal_error_rms_m),
            f(r.goal_error_max_m)
        );
        say!("  nearest obstacle m: {}", f(r.min_obstacle_distance_m));
        say!("  max mocap age s: {}", f(r.max_mocap_age_s));
        say!("  ticks without link: {}", r.link_lost_ticks);
        if !r.steps.is_empty() {
            say!("  goal steps (as `sim`: worst axis overshoot, 2 % settling):");
            for st in &r.steps {
                say!(
                    "    t {:>7.2} s  ({:.2}, {:.2}, {:.2}) → ({:.2}, {:.2}, {:.2})  overshoot {:>5.1} %  settling {}",
                    st.t_start_s, st.from[0], st.from[1], st.from[2], st.to[0], st.to[1], st.to[2],
                    st.overshoot_pct,
                    st.settling_s.map_or_else(|| "not settled".to_string(), |x| format!("{x:.2} s"))
                );
            }
        }
        say!("  plots: {} {}", svg.display(), error_svg.display());
    }
    Ok(())
}

fn load_daemon_config(path: &std::path::Path) -> anyhow::Result<fieldpilot::daemon::DaemonConfig> {
    let src =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(fieldpilot::daemon::DaemonConfig::from_toml_str(&src)?)
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(t) => t,
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Lands every vehicle that flies, and waits (at most 20 s) until none is in the air.
async fn land_all(sup: &fieldpilot::supervisor::tick::Supervisor) {
    use fieldpilot::supervisor::machine::Mode;
    use fieldpilot::supervisor::tick::Operator;
    let flying: Vec<String> = sup
        .status
        .borrow()
        .iter()
        .filter(|s| {
            matches!(
                s.mode,
                Mode::TakingOff | Mode::Hovering | Mode::Tracking | Mode::Failsafe
            )
        })
        .map(|s| s.name.to_string())
        .collect();
    for name in &flying {
        tracing::info!(vehicle = %name, "shutdown: landing");
        let _ = sup.request(name, Operator::Land).await;
    }
    let mut st = sup.status.clone();
    let _ = tokio::time::timeout(std::time::Duration::from_secs(20), async {
        loop {
            if st.borrow_and_update().iter().all(|s| {
                !matches!(
                    s.mode,
                    Mode::Landing
                        | Mode::TakingOff
                        | Mode::Hovering
                        | Mode::Tracking
                        | Mode::Failsafe
                )
            }) {
                return;
            }
            if st.changed().await.is_err() {
                return;
            }
        }
    })
    .await;
}

/// The command line's overrides of the configuration.
fn apply_run_args(cfg: &mut fieldpilot::daemon::DaemonConfig, args: &RunArgs) {
    if let Some(l) = args.listen {
        cfg.api.listen = l;
    }
    if let Some(d) = &args.log_dir {
        cfg.log_dir = Some(d.clone());
    }
    if args.tlog {
        cfg.record.tlog = true;
    }
}

fn run_daemon(args: RunArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(p) => load_daemon_config(p)?,
        None => fieldpilot::daemon::DaemonConfig::demo(),
    };
    apply_run_args(&mut cfg, &args);
    cfg.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    // Outside the async block: a runtime must not be dropped inside another's (an early error
    // return would).
    let api_rt = api_runtime()?;
    let api = api_rt.handle().clone();
    let ran = rt.block_on(async move {
        let cancel = tokio_util::sync::CancellationToken::new();
        // Registered with the API's own runtime, as the connections it accepts.
        let listener = {
            let _api = api.enter();
            fieldpilot::api::guard::bind(cfg.api.listen)
        }
        .with_context(|| format!("binding the API to {}", cfg.api.listen))?;
        let addr = listener.local_addr()?;
        let (running, mocks, rig) = fieldpilot::daemon::start(cfg.clone(), cancel.clone()).await?;
        say!(
            "fieldpilot: API on http://{addr}/api/v1 ({})",
            if cfg.mock.enabled { "mock lab" } else { "lab" }
        );
        let sup = running.supervisor.clone();
        let recorder = running.recorder.clone();
        // The API keeps serving while the vehicles land (the page shows it); it stops, SSE
        // streams included, once `cancel` fires below.
        let listener = fieldpilot::api::guard::LimitedListener::new(
            listener,
            cfg.api.max_connections,
            running.guard.clone(),
        );
        let server = axum::serve(
            listener,
            fieldpilot::api::app(running)
                .into_make_service_with_connect_info::<fieldpilot::api::guard::Remote>(),
        )
        .with_graceful_shutdown(cancel.clone().cancelled_owned());
        let mut server = api.spawn(std::future::IntoFuture::into_future(server));
        tokio::select! {
            _ = shutdown_signal() => tracing::info!("stop requested"),
            r = &mut server => {
                tracing::error!(result = ?r, "the API server stopped by itself");
            }
        }
        // Ordered shutdown: land whatever flies (bounded), then stop every task.
        land_all(&sup).await;
        cancel.cancel();
        if !server.is_finished()
            && tokio::time::timeout(std::time::Duration::from_secs(5), &mut server)
                .await
                .is_err()
        {
            tracing::warn!("the API server did not stop within 5 s");
            server.abort();
        }
        // Every row queued so far written, every open log flushed and synced.
        if let Some(logs) = &sup.logs {
            logs.finish();
        }
        // The recording's last records, its summary and end written (its thread stops); with
        // each vehicle's clock against ours as TIMESYNC last measured it.
        if let Some(r) = &recorder {
            let mut clocks = std::collections::BTreeMap::new();
            for v in sup.status.borrow().iter() {
                if let Some(o) = v.clock_offset_s {
                    clocks.insert(format!("{}.clock_offset_s", v.name), format!("{o:.9}"));
                }
                if let Some(rtt) = v.timesync_rtt_ms {
                    clocks.insert(format!("{}.timesync_rtt_ms", v.name), format!("{rtt:.6}"));
                }
            }
            r.metadata("timesync", clocks);
            r.close(std::time::Duration::from_secs(10));
        }
        for m in mocks {
            m.stop().await;
        }
        if let Some(r) = rig {
            r.stop().await;
        }
        say!("fieldpilot: stopped");
        Ok::<(), anyhow::Error>(())
    });
    api_rt.shutdown_background();
    ran
}

/// The API's own runtime, on its own thread (`fieldpilot-api`): a swarm's link sessions keep the
/// main runtime's workers busy (hundreds of tasks woken by the vehicles' telemetry), and a
/// request queued behind them waited its turn among them; on a thread of its own the kernel
/// schedules the API as it schedules any other program.
fn api_runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("fieldpilot-api")
        .enable_all()
        .build()
}

#[derive(Clone, Copy, ValueEnum)]
enum ScenarioArg {
    Paper,
    Static,
    StaticObstacle,
    Square,
    Waypoints,
    Dynamic,
    Random,
}

#[derive(Clone, Copy, ValueEnum)]
enum ControllerArg {
    Pfc,
    Epfc,
    EpfcSafe,
}

#[derive(Clone, Copy, ValueEnum)]
enum PlantArg {
    Lag,
    Ardrone,
    Quadrotor,
}

#[derive(clap::Args)]
struct SimArgs {
    /// The course to fly.
    #[arg(long, value_enum, default_value = "paper")]
    scenario: ScenarioArg,
    /// The control law (ignored with --compare).
    #[arg(long, value_enum, default_value = "epfc")]
    controller: ControllerArg,
    /// The vehicle model (overrides plant.kind of --config).
    #[arg(long, value_enum)]
    plant: Option<PlantArg>,
    /// TOML file with gains, plant parameters, controller period and scenario parameters.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run the PFC, the ePFC and epfc-safe on the same scenario and print the paper-style table.
    #[arg(long)]
    compare: bool,
    /// Print one JSON object to stdout instead of the table.
    #[arg(long)]
    json: bool,
    /// Write the trace (CSV) and plots (SVG) into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Number of obstacles of the random scenario.
    #[arg(long, value_name = "K")]
    obstacles: Option<usize>,
    /// Identify the plant from a simulated identification flight first (velocity steps on
    /// each axis), and fly with the epfc-safe gains derived from it (`--json` adds `tuning`).
    #[arg(long)]
    tune: bool,
    /// Seed of the random scenario, noise and gusts.
    #[arg(long, value_name = "N", conflicts_with = "seeds")]
    seed: Option<u64>,
    /// Batch mode: run every seed A..B (inclusive) and print the success rate (no collision, no
    /// timeout), worst clearance and median completion time.
    #[arg(long, value_name = "A..B", value_parser = parse_seeds, conflicts_with = "out")]
    seeds: Option<(u64, u64)>,
}

fn parse_seeds(s: &str) -> Result<(u64, u64), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected A..B, got {s:?}"))?;
    let a: u64 = a.trim().parse().map_err(|e| format!("{a:?}: {e}"))?;
    let b: u64 = b.trim().parse().map_err(|e| format!("{b:?}: {e}"))?;
    if b < a {
        return Err(format!("{a}..{b}: the last seed is before the first"));
    }
    if b - a >= 100_000 {
        return Err("at most 100000 seeds".into());
    }
    Ok((a, b))
}

fn scenario_kind(a: ScenarioArg) -> ScenarioKind {
    match a {
        ScenarioArg::Paper => ScenarioKind::Paper,
        ScenarioArg::Static => ScenarioKind::Static,
        ScenarioArg::StaticObstacle => ScenarioKind::StaticObstacle,
        ScenarioArg::Square => ScenarioKind::Square,
        ScenarioArg::Waypoints => ScenarioKind::Waypoints,
        ScenarioArg::Dynamic => ScenarioKind::Dynamic,
        ScenarioArg::Random => ScenarioKind::Random,
    }
}

/// `sim --tune`: the plant identified from a simulated identification flight, the gains
/// derived set in `cfg`; said on stderr unless `json`.
fn sim_tuning(
    cfg: &mut SimConfig,
    tune: bool,
    json: bool,
) -> anyhow::Result<Option<fieldpilot::tune::SimTuning>> {
    if !tune {
        return Ok(None);
    }
    let t = fieldpilot::tune::tune_sim(cfg).map_err(anyhow::Error::msg)?;
    if !json {
        let m = t.horizontal.model.as_ref();
        let f = |x: Option<f64>| x.unwrap_or(f64::NAN);
        eprintln!(
            "tuned: identified τ {:.3} s, dead time {:.3} s, gain {:.3} (fit {:.1} %): λ1 {:.3}, ζ {:.2}, lag_s {:.3}, plant_gain {:.3}, λ2 {:.3} (phase margin {:.0}°, gain margin {:.1})",
            f(m.map(|m| m.tau_s)),
            f(m.map(|m| m.dead_time_s)),
            f(m.map(|m| m.gain)),
            f(m.map(|m| m.fit_pct)),
            t.gains.lambda1,
            t.gains.damping_ratio,
            t.gains.lag_s,
            t.gains.plant_gain,
            t.gains.lambda2,
            t.gains.phase_margin_deg,
            t.gains.gain_margin
        );
    }
    Ok(Some(t))
}

/// `sim --json`'s object, with what `--tune` identified and set under `tuning`.
fn with_tuning(
    mut v: serde_json::Value,
    t: &Option<fieldpilot::tune::SimTuning>,
) -> anyhow::Result<serde_json::Value> {
    if let (Some(t), Some(o)) = (t, v.as_object_mut()) {
        o.insert("tuning".into(), serde_json::to_value(t)?);
    }
    Ok(v)
}

fn run_sim(args: SimArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(path) => SimConfig::load(path)?,
        None => SimConfig::default(),
    };
    if let Some(p) = args.plant {
        cfg.plant.kind = match p {
            PlantArg::Lag => PlantKind::Lag,
            PlantArg::Ardrone => PlantKind::Ardrone,
            PlantArg::Quadrotor => PlantKind::Quadrotor,
        };
    }
    if let Some(k) = args.obstacles {
        cfg.scenario.obstacles = k;
    }
    if let Some(s) = args.seed {
        cfg.scenario.seed = s;
    }
    cfg.validate()?;
    let tuning = sim_tuning(&mut cfg, args.tune, args.json)?;
    let scenario = Scenario::build(scenario_kind(args.scenario), &cfg.scenario);
    let kinds: Vec<ControllerKind> = if args.compare {
        vec![
            ControllerKind::Pfc,
            ControllerKind::Epfc,
            ControllerKind::EpfcSafe,
        ]
    } else {
        vec![match args.controller {
            ControllerArg::Pfc => ControllerKind::Pfc,
            ControllerArg::Epfc => ControllerKind::Epfc,
            ControllerArg::EpfcSafe => ControllerKind::EpfcSafe,
        }]
    };
    if let Some((a, b)) = args.seeds {
        let results: Vec<_> = kinds
            .iter()
            .map(|k| batch(&cfg, scenario.kind, *k, a, b))
            .collect();
        if args.json {
            let text = if args.compare {
                let map: serde_json::Map<String, serde_json::Value> = results
                    .iter()
                    .map(|r| Ok((r.controller.to_string(), serde_json::to_value(r)?)))
                    .collect::<Result<_, serde_json::Error>>()?;
                serde_json::to_string(&with_tuning(map.into(), &tuning)?)?
            } else {
                serde_json::to_string(&with_tuning(serde_json::to_value(&results[0])?, &tuning)?)?
            };
            say!("{text}");
        } else {
            say!("{}", batch_table(&results).trim_end());
        }
        return Ok(());
    }
    let results: Vec<_> = kinds
        .iter()
        .map(|k| sim::run(&cfg, &scenario, *k))
        .collect();
    if let Some(dir) = &args.out {
        for r in &results {
            let d = if args.compare {
                dir.join(r.controller.name())
            } else {
                dir.clone()
            };
            write_outputs(&d, &scenario, r, cfg.controller.p_star)
                .with_context(|| format!("writing {}", d.display()))?;
        }
    }
    if args.json {
        let text = if args.compare {
            let map: serde_json::Map<String, serde_json::Value> = results
                .iter()
                .map(|r| {
                    Ok((
                        r.controller.name().to_string(),
                        serde_json::to_value(RunJson::new(r))?,
                    ))
                })
                .collect::<Result<_, serde_json::Error>>()?;
            serde_json::to_string(&with_tuning(map.into(), &tuning)?)?
        } else {
            serde_json::to_string(&with_tuning(
                serde_json::to_value(RunJson::new(&results[0]))?,
                &tuning,
            )?)?
        };
        say!("{text}");
    } else {
        let refs: Vec<_> = results.iter().collect();
        say!("{}", compare_table(&refs).trim_end());
    }
    Ok(())
}

/// Logs to stderr. `FIELDPILOT_LOG` (or `RUST_LOG`) is an env_logger-style filter — a level
/// (`debug`), or a default level plus per-module ones (`warn,fieldpilot::link=debug`); default
/// `info`. `FIELDPILOT_LOG_FORMAT=json` writes one JSON object per line instead of text.
fn init_logging() {
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    let spec = std::env::var("FIELDPILOT_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| "info".into());
    let (filter, bad) = match spec.parse::<tracing_subscriber::filter::Targets>() {
        Ok(f) if !spec.trim().is_empty() => (f, None),
        Ok(_) | Err(_) => (
            tracing_subscriber::filter::Targets::new()
                .with_default(tracing_subscriber::filter::LevelFilter::INFO),
            Some(spec),
        ),
    };
    let json = std::env::var("FIELDPILOT_LOG_FORMAT").is_ok_and(|f| f == "json");
    let registry = tracing_subscriber::registry().with(filter);
    let _ = if json {
        registry
            .with(
                tracing_subscriber::fmt::layer()
                    .json()
                    .with_writer(std::io::stderr),
            )
            .try_init()
    } else {
        registry
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_ansi(false),
            )
            .try_init()
    };
    if let Some(spec) = bad {
        tracing::warn!(filter = %spec, "FIELDPILOT_LOG is not a valid filter; logging at info");
    }
}

/// Reads a recording of `fieldpilot run`, refusing another program's or another layout's.
fn read_recording(file: &std::path::Path) -> anyhow::Result<fieldpilot::record::read::Recording> {
    let rec = fieldpilot::record::read::read_file(file)?;
    rec.fieldpilot_meta()
        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    if let Some(t) = &rec.truncated {
        eprintln!(
            "fieldpilot: warning: {}: {t}; read {} messages before it",
            file.display(),
            rec.messages.len()
        );
    }
    Ok(rec)
}

fn export_csv(file: &std::path::Path, out: Option<PathBuf>) -> anyhow::Result<Vec<PathBuf>> {
    let rec = read_recording(file)?;
    let dir = out.unwrap_or_else(|| {
        file.parent()
            .map(std::path::Path::to_path_buf)
            .unwrap_or_default()
    });
    let logs = fieldpilot::record::csv::export(&rec, &dir)?;
    if logs.is_empty() {
        anyhow::bail!("{}: no flight in it (no take-off)", file.display());
    }
    Ok(logs)
}

fn export_tlog(file: &std::path::Path, out: Option<PathBuf>) -> anyhow::Result<()> {
    let rec = read_recording(file)?;
    let dir = out.unwrap_or_else(|| {
        file.parent()
            .map(std::path::Path::to_path_buf)
            .unwrap_or_default()
    });
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "recording".into());
    let tlogs = fieldpilot::record::tlog::export(&rec, &stem, &dir)?;
    if tlogs.is_empty() {
        anyhow::bail!("{}: no vehicle's MAVLink in it", file.display());
    }
    for t in tlogs {
        say!(
            "{}: {} frames from the vehicle, {} to it",
            t.path.display(),
            t.rx_frames,
            t.tx_frames
        );
    }
    Ok(())
}

fn run_replay(
    file: &std::path::Path,
    sets: &[String],
    opts: &fieldpilot::replay::Options,
    json: bool,
) -> anyhow::Result<()> {
    let rec = read_recording(file)?;
    let started = std::time::Instant::now();
    let r = fieldpilot::replay::replay_with(&rec, sets, opts)?;
    let took = started.elapsed().as_secs_f64();
    if json {
        let mut v = serde_json::to_value(&r)?;
        v["replay_s"] = serde_json::json!(took);
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        say!(
            "{}: {:.1} s of recording replayed in {took:.2} s ({:.0}x real time): {} mocap messages, {} frames; hash {}",
            file.display(),
            r.span_s,
            r.span_s / took.max(1e-9),
            r.mocap_messages,
            r.frames,
            r.hash
        );
        for v in &r.vehicles {
            say!(
                "  {}: {} steps, {} flown, {} identical; setpoint difference RMS {:.6} m/s, max {:.6} m/s; fastest setpoint {:.3} m/s recorded, {:.3} m/s replayed",
                v.name,
                v.steps,
                v.flown,
                v.identical,
                v.setpoint_diff_rms,
                v.setpoint_diff_max,
                v.recorded_speed_max,
                v.replayed_speed_max
            );
            let m = &v.machine;
            if m.replayed {
                say!(
                    "    state machine: {} steps, {} with the recorded mode; {} that acted, {} identical; {} goals planned, {} identical; {} requests, {} with the recorded verdict",
                    m.steps,
                    m.modes_identical,
                    m.actions,
                    m.actions_identical,
                    m.goals,
                    m.goals_identical,
                    m.requests,
                    m.requests_identical
                );
            }
        }
        for p in &r.plant {
            say!("{}", plant_summary(p));
        }
    }
    match (&r.first_difference, sets.is_empty() && opts.plant.is_none()) {
        (Some(d), true) => anyhow::bail!("the replay differs from the recording: {d}"),
        (Some(d), false) => {
            if !json && !sets.is_empty() {
                say!("with {}: first difference {d}", sets.join(" "));
            }
            Ok(())
        }
        (None, _) => Ok(()),
    }
}

/// One vehicle's `--plant` what-if, for people.
fn plant_summary(p: &fieldpilot::replay::plant::PlantReplay) -> String {
    let clear = |c: Option<f64>| c.map_or("—".to_string(), |c| format!("{c:.3} m"));
    let mut s = format!(
        "  {} on the {} plant: {} segment(s), {} steps; position {:.3} m RMS, {:.3} m max from the flown\n    goal error RMS / worst final: flown {:.3} / {:.3} m, simulated {:.3} / {:.3} m; nearest obstacle: flown {}, simulated {}; fastest: flown {:.2} m/s, simulated {:.2} m/s",
        p.name,
        p.plant,
        p.segments,
        p.steps,
        p.position_diff_rms_m,
        p.position_diff_max_m,
        p.recorded.goal_error_rms_m,
        p.recorded.final_goal_error_m,
        p.simulated.goal_error_rms_m,
        p.simulated.final_goal_error_m,
        clear(p.recorded.min_clearance_m),
        clear(p.simulated.min_clearance_m),
        p.recorded.max_speed_m_s,
        p.simulated.max_speed_m_s,
    );
    if let Some(plot) = &p.plot {
        s.push_str(&format!("\n    {}", plot.display()));
    }
    s
}

fn record_info(file: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let rec = fieldpilot::record::read::read_file(file)?;
    let meta = rec.fieldpilot_meta().ok();
    let span = rec
        .messages
        .iter()
        .map(|m| m.log_ns)
        .fold(None, |acc: Option<(u64, u64)>, t| {
            Some(acc.map_or((t, t), |(a, b)| (a.min(t), b.max(t))))
        });
    let counts = rec.counts();
    if json {
        let v = serde_json::json!({
            "profile": rec.profile,
            "library": rec.library,
            "version": meta.and_then(|m| m.get("version")),
            "complete": rec.complete,
            "truncated": rec.truncated,
            "messages": rec.messages.len(),
            "start_ns": span.map(|s| s.0),
            "end_ns": span.map(|s| s.1),
            "channels": counts,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    say!(
        "{}: {} messages over {:.1} s, {}",
        file.display(),
        rec.messages.len(),
        span.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9),
        match &rec.truncated {
            None => "complete".to_string(),
            Some(t) => format!("cut short ({t})"),
        }
    );
    for (topic, n) in counts {
        let enc = rec
            .channels
            .get(&topic)
            .map(|c| c.encoding.as_str())
            .unwrap_or("");
        say!("  {topic:<32} {n:>9}  {enc}");
    }
    Ok(())
}

fn record_recover(file: &std::path::Path, out: Option<PathBuf>) -> anyhow::Result<()> {
    let out = out.unwrap_or_else(|| {
        let stem = file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "recording".into());
        file.with_file_name(format!("{stem}-recovered.mcap"))
    });
    let rec = fieldpilot::record::read::recover(file, &out)?;
    say!(
        "{}: {} messages recovered{}",
        out.display(),
        rec.messages.len(),
        rec.truncated
            .as_deref()
            .map(|t| format!(" (the original {t})"))
            .unwrap_or_default()
    );
    Ok(())
}

fn main() -> ExitCode {
    init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        None => run_daemon(RunArgs::default()),
        Some(Command::Run(args)) => run_daemon(args),
        Some(Command::Config {
            what: ConfigCommand::Check { file },
        }) => load_daemon_config(&file).map(|c| {
            for w in c.warnings() {
                eprintln!("fieldpilot: warning: {w}");
            }
            say!("{}: ok ({} vehicle(s))", file.display(), c.vehicles.len());
        }),
        Some(Command::Sim(args)) => run_sim(args),
        Some(Command::Report { log, json }) => run_report(&log, json),
        Some(Command::Identify { log, json }) => run_identify(&log, json),
        Some(Command::Tune { log, json }) => run_tune(&log, json),
        Some(Command::Mock(args)) => run_mock(args),
        Some(Command::Health { api, timeout }) => check_health(&api, timeout),
        Some(Command::Export {
            what: ExportCommand::Tlog { file, out },
        }) => export_tlog(&file, out),
        Some(Command::Export {
            what: ExportCommand::Csv { file, out },
        }) => export_csv(&file, out).map(|logs| {
            for l in logs {
                say!("{}", l.display());
            }
        }),
        Some(Command::Replay {
            file,
            set,
            plant,
            plant_config,
            out,
            json,
        }) => (|| {
            let opts = fieldpilot::replay::Options {
                plant: match (plant, &plant_config) {
                    (None, None) => None,
                    _ => Some(
                        plant_of(plant, plant_config.as_deref(), Default::default)
                            .map_err(|e| anyhow::anyhow!("--plant: {e}"))?,
                    ),
                },
                out,
            };
            run_replay(&file, &set, &opts, json)
        })(),
        Some(Command::Record {
            what: RecordCommand::Info { file, json },
        }) => record_info(&file, json),
        Some(Command::Record {
            what: RecordCommand::Recover { file, out },
        }) => record_recover(&file, out),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fieldpilot: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
