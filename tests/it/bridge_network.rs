//! `manikin bridge` beyond one machine's loopback.
//!
//! - **Mutual TLS.** A bridge listening on `tls/` with the lab's certificates refuses a peer whose
//!   certificate another authority signed (even one that trusts the lab's authority, so would
//!   accept the service), and a peer speaking plain TCP; it counts them (`refused=`), and none of
//!   their frames reaches the service; a peer with the lab's certificate drives it.
//! - **Network faults.** Two network namespaces, the service's host (serve, device-sim and a
//!   listening bridge) and the mocap room (the scripted mocap and a `--remote-service` bridge),
//!   each joined to this namespace by a veth pair, and a fault proxy of this test's own between
//!   the two bridges (mutual TLS through it, as across a lab). In turn: 200 ms of delay, a 2 s
//!   stall, a link throttled below the mocap's rate, a 5 s partition (the service's link set down
//!   in its namespace, then up) and connections reset. Each time the service's remote points hold
//!   then fade (or keep tracking under delay), the body does not fast-forward through the missed
//!   seconds (the frames the backlog delivers at the heal are stale: dropped and counted at the
//!   bridge), the bridges reconnect by themselves, and every command sent to the device is finite
//!   and within its limits. Every frame the room sent is accounted for at the service's bridge:
//!   published, stale, or lost (a gap of the sender's seqs).

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::bridge_zenoh::{
    carried, every_step, free_port, held_then_faded, left_hand_of, tracking, Ending,
};
use crate::support::{command_wrong, diagnostics_until, serial, wait_for, Instance, BOUND};
use client::Reader;
use shm_types::{point_flags, topology, AvatarState, Diagnostics, WrenchCommand};

/// The scripted mocap's rate (`manikin mocap --scripted`'s default), Hz.
const MOCAP_HZ: f64 = 120.0;
/// The bridges' `--max-frame-age-ms` (their default), s.
const MAX_AGE_S: f64 = 0.25;

/// Certificates made by `scripts/bridge-certs.sh`, in a directory removed at the end.
struct Certs {
    dir: PathBuf,
}

impl Certs {
    fn new(tag: &str) -> Certs {
        let dir = std::env::temp_dir().join(format!("manikin-certs-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Certs { dir }
    }

    fn script(&self, args: &[&str]) {
        let out = Command::new("bash")
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/bridge-certs.sh"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "bridge-certs.sh {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// An authority of its own, `DIR/AUTHORITY/ca.pem`.
    fn authority(&self, authority: &str) {
        self.script(&["ca", self.dir.join(authority).to_str().unwrap()]);
    }

    /// A host's certificate, signed by `authority`, for the addresses `sans`.
    fn host(&self, authority: &str, name: &str, sans: &[&str]) {
        let d = self.dir.join(authority);
        let mut args = vec!["host", d.to_str().unwrap(), name];
        args.extend_from_slice(sans);
        self.script(&args);
    }

    /// `--tls-ca` of `trusts`, `--tls-cert` and `--tls-key` of `name` signed by `signed_by`.
    fn flags(&self, trusts: &str, signed_by: &str, name: &str) -> Vec<String> {
        let p = |a: &str, f: &str| self.dir.join(a).join(f).display().to_string();
        vec![
            "--tls-ca".into(),
            p(trusts, "ca.pem"),
            "--tls-cert".into(),
            p(signed_by, &format!("{name}.pem")),
            "--tls-key".into(),
            p(signed_by, &format!("{name}.key")),
        ]
    }
}

impl Drop for Certs {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// `manikin bridge --zenoh --key KEY` with `extra` and `tls` flags, in `inst` (through `wrapper`).
fn bridge(
    inst: &Instance,
    wrapper: &[&str],
    name: &str,
    key: &str,
    extra: &[&str],
    tls: &[String],
) -> usize {
    let mut args = vec!["bridge", "--zenoh", "--key", key];
    args.extend_from_slice(extra);
    args.extend(strs(tls));
    inst.spawn_wrapped(wrapper, name, &args)
}

#[test]
fn a_peer_without_the_labs_certificate_is_refused_counted_and_never_reaches_the_service() {
    let _g = serial();
    let certs = Certs::new("tls");
    certs.authority("lab");
    certs.authority("rogue");
    certs.host("lab", "service", &["IP:127.0.0.1"]);
    certs.host("lab", "room", &["IP:127.0.0.1"]);
    certs.host("rogue", "intruder", &["IP:127.0.0.1"]);
    let a = Instance::new("btA", Duration::from_secs(90));
    let b = Instance::new("btB", Duration::from_secs(90));
    let (port, key) = (free_port(), format!("manikin-test-t{}", std::process::id()));
    let endpoint = format!("tls/127.0.0.1:{port}");
    let serve = b.spawn("serve", &["serve"]);
    let mut diag = Reader::<Diagnostics>::diagnostics(&b.domain()).unwrap();
    diagnostics_until(&mut diag, "B's service running", BOUND, |_| true);
    let bridge_b = bridge(
        &b,
        &[],
        "bridge-b",
        &key,
        &["--listen", &endpoint],
        &certs.flags("lab", "lab", "service"),
    );
    let mocap = a.spawn("mocap", &["mocap", "--scripted"]);
    // The listener is up once a TCP connection is taken (this probe, which speaks no TLS, is
    // itself a refused peer).
    wait_for("bridge B listening", BOUND, || {
        TcpStream::connect(("127.0.0.1", port)).ok()
    });

    // An intruder that trusts the lab's authority (so it would accept the service's bridge) but
    // shows a certificate another authority signed, and a peer speaking plain TCP to the TLS
    // port. Both send the room's frames for three seconds: none may reach the service.
    let intruder = bridge(
        &a,
        &[],
        "bridge-intruder",
        &key,
        &[
            "--remote-service",
            "--allow",
            "mocap",
            "--connect",
            &endpoint,
        ],
        &certs.flags("lab", "rogue", "intruder"),
    );
    let plain_endpoint = format!("tcp/127.0.0.1:{port}");
    let plain = bridge(
        &a,
        &[],
        "bridge-plain",
        &key,
        &[
            "--remote-service",
            "--allow",
            "mocap",
            "--connect",
            &plain_endpoint,
        ],
        &[],
    );
    let until = Instant::now() + Duration::from_secs(3);
    let mut diagnostics = 0;
    while Instant::now() < until {
        if let Some(d) = diag.latest().unwrap() {
            diagnostics += 1;
            assert_eq!(
                d.mocap_seq, 0,
                "a frame from a peer without the lab's certificate reached the service"
            );
            assert_eq!(d.mocap_connected, 0);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(diagnostics >= 10, "{diagnostics} Diagnostics read");
    for (i, what) in [(intruder, "intruder"), (plain, "plain")] {
        let (status, _, err) = a.stop(i);
        assert!(status.success(), "{what}: {err}");
        let c = carried(&err);
        assert!(c["mocap_out"] > 100, "the {what} bridge sent frames: {err}");
        assert_eq!(c["avatar_in"] + c["diagnostics_in"], 0, "{what}: {err}");
    }

    // The room's bridge, with the lab's certificate, drives the service.
    let room = bridge(
        &a,
        &[],
        "bridge-room",
        &key,
        &["--remote-service", "--connect", &endpoint],
        &certs.flags("lab", "lab", "room"),
    );
    let used = diagnostics_until(&mut diag, "the room's frames used", BOUND, |d| {
        d.mocap_seq > 0 && d.mocap_connected == 1
    });
    assert_eq!(used.rejected_inputs, 0, "{:?}", used.rejected);
    // ... and the service's AvatarState reaches the room's domain through it (waited for: on a
    // loaded machine the room's subscriber may match after its first frames were used).
    let mut room_avatars = Reader::<AvatarState>::avatar(&a.domain()).unwrap();
    wait_for("the service's AvatarState in the room", BOUND, || {
        room_avatars.latest().ok().flatten()
    });
    drop(room_avatars);
    let (_, _, err_room) = a.stop(room);
    let (status, _, err_b) = b.stop(bridge_b);
    assert!(status.success(), "{err_b}");
    let (cr, cb) = (carried(&err_room), carried(&err_b));
    eprintln!("room {cr:?}\nservice's bridge {cb:?}");
    assert!(
        cr["avatar_in"] > 0,
        "the service's AvatarState reached the room: {err_room}"
    );
    // The probe, and at least one attempt of each of the two peers (they retry every second).
    assert!(cb["refused"] >= 3, "refused peers counted: {err_b}");
    assert!(err_b.contains("manikin bridge: refused a peer"), "{err_b}");
    assert!(
        cb["mocap_in"] > 0 && cb["mocap_in"] <= cr["mocap_out"],
        "{err_b}"
    );
    drop(diag);
    a.stop(mocap);
    b.stop(serve);

    // Beyond loopback without authentication: refused at the start, saying what to do.
    let out = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(["bridge", "--zenoh", "--prefix", "it-bridge-open"])
        .args(["--listen", "tcp/0.0.0.0:7447"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(bridge::AUTH_REFUSAL), "{err}");
    assert!(client::domain::instance_files("it-bridge-open").is_empty());
    assert!(a.leftover_files().is_empty(), "{:?}", a.leftover_files());
    assert!(b.leftover_files().is_empty(), "{:?}", b.leftover_files());
}

/// What the fault proxy does to the bytes it carries.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    Pass,
    /// Each chunk is written this long after it was read.
    Delay(Duration),
    /// Nothing is written; the queue fills, then the sender's TCP window.
    Stall,
    /// At most this many bytes per second are written.
    Throttle(f64),
}

/// Bytes a direction of the proxy queues before it stops reading (then TCP pushes back and the
/// sender's zenoh drops, as at a router's full queue).
const PROXY_QUEUE_BYTES: usize = 256 * 1024;

/// A TCP relay between the two bridges, one pair of sockets per connection, with [`Fault`]s.
struct FaultProxy {
    fault: Arc<Mutex<Fault>>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
    stop: Arc<AtomicBool>,
    accepted: Arc<AtomicU64>,
}

/// Chunks read (when, bytes), the bytes queued, and whether either side closed.
type Chunks = (VecDeque<(Instant, Vec<u8>)>, usize, bool);

struct Queue {
    chunks: Mutex<Chunks>,
    changed: Condvar,
}

/// One direction: a reader thread queues what `from` sends, this thread writes it to `to` as the
/// fault says. Either side closing closes both.
fn pump(mut from: TcpStream, mut to: TcpStream, fault: Arc<Mutex<Fault>>) {
    let q = Arc::new(Queue {
        chunks: Mutex::new((VecDeque::new(), 0, false)),
        changed: Condvar::new(),
    });
    let reader = {
        let (q, to) = (q.clone(), to.try_clone().unwrap());
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 16 * 1024];
            loop {
                let n = match from.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => n,
                };
                let mut c = q.chunks.lock().unwrap();
                c.0.push_back((Instant::now(), buf[..n].to_vec()));
                c.1 += n;
                q.changed.notify_all();
                while c.1 > PROXY_QUEUE_BYTES && !c.2 {
                    c = q.changed.wait(c).unwrap();
                }
                if c.2 {
                    break;
                }
            }
            q.chunks.lock().unwrap().2 = true;
            q.changed.notify_all();
            let _ = from.shutdown(Shutdown::Both);
            let _ = to.shutdown(Shutdown::Both);
        })
    };
    loop {
        let f = *fault.lock().unwrap();
        let chunk = {
            let mut c = q.chunks.lock().unwrap();
            if c.2 {
                break;
            }
            if f == Fault::Stall || c.0.is_empty() {
                let _ = q.changed.wait_timeout(c, Duration::from_millis(5)).unwrap();
                continue;
            }
            let chunk = c.0.pop_front().unwrap();
            c.1 -= chunk.1.len();
            q.changed.notify_all();
            chunk
        };
        if let Fault::Delay(d) = f {
            let due = chunk.0 + d;
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        if to.write_all(&chunk.1).is_err() {
            break;
        }
        if let Fault::Throttle(rate) = f {
            std::thread::sleep(Duration::from_secs_f64(chunk.1.len() as f64 / rate));
        }
    }
    q.chunks.lock().unwrap().2 = true;
    q.changed.notify_all();
    let _ = to.shutdown(Shutdown::Both);
    let _ = reader.join();
}

/// Makes the socket's close send a reset (SO_LINGER 0).
fn reset_on_close(s: &TcpStream) {
    use std::os::fd::AsRawFd;
    let linger = libc::linger {
        l_onoff: 1,
        l_linger: 0,
    };
    // SAFETY: setsockopt on an open socket of this process, with a linger of its size.
    unsafe {
        libc::setsockopt(
            s.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_LINGER,
            (&linger as *const libc::linger).cast(),
            std::mem::size_of::<libc::linger>() as libc::socklen_t,
        )
    };
}

impl FaultProxy {
    fn start(listen: SocketAddr, upstream: SocketAddr) -> FaultProxy {
        let l = TcpListener::bind(listen).unwrap();
        l.set_nonblocking(true).unwrap();
        let p = FaultProxy {
            fault: Arc::new(Mutex::new(Fault::Pass)),
            conns: Arc::new(Mutex::new(Vec::new())),
            stop: Arc::new(AtomicBool::new(false)),
            accepted: Arc::new(AtomicU64::new(0)),
        };
        let (fault, conns, stop, accepted) = (
            p.fault.clone(),
            p.conns.clone(),
            p.stop.clone(),
            p.accepted.clone(),
        );
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let Ok((down, _)) = l.accept() else {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                };
                let _ = down.set_nonblocking(false);
                let Ok(up) = TcpStream::connect_timeout(&upstream, Duration::from_secs(1)) else {
                    continue;
                };
                accepted.fetch_add(1, Ordering::Relaxed);
                for s in [&down, &up] {
                    let _ = s.set_nodelay(true);
                }
                {
                    let mut c = conns.lock().unwrap();
                    c.push(down.try_clone().unwrap());
                    c.push(up.try_clone().unwrap());
                }
                let (d2, u2) = (down.try_clone().unwrap(), up.try_clone().unwrap());
                let (f1, f2) = (fault.clone(), fault.clone());
                std::thread::spawn(move || pump(down, up, f1));
                std::thread::spawn(move || pump(u2, d2, f2));
            }
        });
        p
    }

    fn set(&self, f: Fault) {
        *self.fault.lock().unwrap() = f;
    }

    /// Cuts every connection, each side reset.
    fn reset(&self) {
        for s in self.conns.lock().unwrap().drain(..) {
            reset_on_close(&s);
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.reset();
    }
}

/// Runs `ip ARGS`; its stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| e.to_string())?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Two network namespaces, the service's host (`a`, 10.201.1.2) and the mocap room (`b`,
/// 10.201.2.2), each joined to this namespace (10.201.1.1, 10.201.2.1) by a veth pair; removed
/// with their links at the end.
struct Namespaces {
    a: String,
    b: String,
    /// The service's host's end of its link, inside its namespace.
    a_link: String,
}

impl Namespaces {
    fn make() -> Result<Namespaces, String> {
        let tag = format!("mk{}", std::process::id() % 100_000);
        let n = Namespaces {
            a: format!("{tag}a"),
            b: format!("{tag}b"),
            a_link: format!("{tag}a1"),
        };
        n.remove();
        for (ns, net) in [(&n.a, "1"), (&n.b, "2")] {
            let (outer, inner) = (format!("{ns}0"), format!("{ns}1"));
            ip(&["netns", "add", ns])?;
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ])?;
            ip(&["link", "set", &inner, "netns", ns])?;
            ip(&["addr", "add", &format!("10.201.{net}.1/24"), "dev", &outer])?;
            ip(&["link", "set", &outer, "up"])?;
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.201.{net}.2/24"),
                "dev",
                &inner,
            ])?;
            ip(&["-n", ns, "link", "set", &inner, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(n)
    }

    fn exec(ns: &str) -> [&str; 4] {
        ["ip", "netns", "exec", ns]
    }

    /// The service's host's link down (a partition) or up (the heal).
    fn link_a(&self, up: bool) {
        ip(&[
            "-n",
            &self.a,
            "link",
            "set",
            &self.a_link,
            if up { "up" } else { "down" },
        ])
        .unwrap();
    }

    fn remove(&self) {
        for ns in [&self.a, &self.b] {
            let _ = ip(&["link", "del", &format!("{ns}0")]);
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        self.remove();
    }
}

/// Every WrenchCommand the service sends, checked (`command_wrong`) by a thread: (checked, wrong,
/// the first wrong one).
type Checked = Arc<Mutex<(u64, u64, Option<String>)>>;

fn command_checker(
    domain: client::Domain,
    stop: Arc<AtomicBool>,
    seen: Checked,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut commands = Reader::<WrenchCommand>::attach_buffered(
            &domain,
            topology::WRENCH_COMMAND,
            "network-command-checker",
            topology::RECORDER_BUFFER_SIZE,
        )
        .unwrap();
        while !stop.load(Ordering::Relaxed) {
            let mut any = false;
            while let Some(c) = commands.oldest().unwrap() {
                any = true;
                let mut s = seen.lock().unwrap();
                s.0 += 1;
                if let Some(w) = command_wrong(&c) {
                    s.1 += 1;
                    s.2.get_or_insert(w);
                }
            }
            if !any {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    })
}

/// After a heal (`healed`): reads every step of `r` until the left hand follows a frame newer
/// than `held` (the frame it was held on); returns that frame and the time from the heal. The
/// service takes the newest frame every step, so a backlog replayed at the heal would show here
/// as the frames just after `held`, one step after another.
fn first_fresh(
    r: &mut Reader<shm_types::AvatarState>,
    held: u64,
    healed: Instant,
    what: &str,
) -> (u64, Duration) {
    loop {
        assert!(
            healed.elapsed() < BOUND,
            "{what}: no frame after {held} within {BOUND:?} of the heal"
        );
        let Some(a) = r.oldest().unwrap() else {
            std::thread::sleep(Duration::from_micros(200));
            continue;
        };
        if let Some((f, seq)) = left_hand_of(&a) {
            if seq > held && f & point_flags::ACTIVE != 0 {
                return (seq, healed.elapsed());
            }
        }
    }
}

#[test]
fn network_faults_hold_then_fade_never_replay_a_backlog_and_the_bridges_reconnect() {
    let _g = serial();
    let name = "network_faults_hold_then_fade_never_replay_a_backlog_and_the_bridges_reconnect";
    if !crate::support::root_or_skip(name) {
        return;
    }
    let ns = match Namespaces::make() {
        Ok(ns) => ns,
        Err(e) if std::env::var_os("CI").is_none() => {
            eprintln!(
                "{name}: network namespaces cannot be made here ({e}), skipped; CI fails instead"
            );
            return;
        }
        Err(e) => panic!("network namespaces cannot be made: {e}"),
    };
    let certs = Certs::new("net");
    certs.authority("lab");
    // The service's bridge is dialled at the proxy's address (10.201.2.1).
    certs.host("lab", "service", &["IP:10.201.1.2", "IP:10.201.2.1"]);
    certs.host("lab", "room", &["IP:10.201.2.2"]);
    let a = Instance::new("bnA", Duration::from_secs(240));
    let b = Instance::new("bnB", Duration::from_secs(240));
    let key = format!("manikin-test-n{}", std::process::id());
    let (in_a, in_b) = (Namespaces::exec(&ns.a), Namespaces::exec(&ns.b));
    let serve = a.spawn_wrapped(
        &in_a,
        "serve",
        &[
            "serve",
            "--mocap-timeout-ms",
            "200",
            "--mocap-fade-ms",
            "300",
        ],
    );
    let device = a.spawn_wrapped(&in_a, "device-sim", &["device-sim"]);
    let bridge_a = bridge(
        &a,
        &in_a,
        "bridge-service",
        &key,
        &["--listen", "tls/10.201.1.2:7447"],
        &certs.flags("lab", "lab", "service"),
    );
    let proxy_port = free_port();
    let proxy = FaultProxy::start(
        format!("10.201.2.1:{proxy_port}").parse().unwrap(),
        "10.201.1.2:7447".parse().unwrap(),
    );
    let bridge_b = bridge(
        &b,
        &in_b,
        "bridge-room",
        &key,
        &[
            "--remote-service",
            "--connect",
            &format!("tls/10.201.2.1:{proxy_port}"),
        ],
        &certs.flags("lab", "lab", "room"),
    );
    // The service's Diagnostics in the room: connected, both ways declared. Then the mocap.
    let mut diag_b = Reader::<Diagnostics>::diagnostics(&b.domain()).unwrap();
    diagnostics_until(
        &mut diag_b,
        "the service's Diagnostics in the room",
        BOUND,
        |_| true,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let seen: Checked = Arc::new(Mutex::new((0, 0, None)));
    let checker = command_checker(a.domain(), stop.clone(), seen.clone());
    let mocap = b.spawn_wrapped(&in_b, "mocap", &["mocap", "--scripted"]);
    let mut every = every_step(&a.domain());
    let mut seq = tracking(&mut every, 0, "the room's mocap driving the service");

    // 200 ms of delay each way: once the service's latency estimate has taken the delay (its two
    // 0.5 s windows; meanwhile the hand may hold, and fade when the onset's 200 ms without a frame
    // passes the timeout), the hand tracks again (the bound on a frame's age is 250 ms). How many
    // steps it then tracks is printed and published, not asserted: the proxy's own sleeps
    // overshoot on a loaded machine, and a frame late by 50 ms more is stale.
    proxy.set(Fault::Delay(Duration::from_millis(200)));
    std::thread::sleep(Duration::from_millis(1000));
    seq = tracking(&mut every, seq, "under 200 ms of delay");
    std::thread::sleep(Duration::from_millis(1000));
    let _ = every.latest();
    let (mut steps, mut tracked, mut held, mut inactive) = (0u64, 0u64, 0u64, 0u64);
    let until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < until {
        match every.oldest().unwrap() {
            Some(s) => {
                steps += 1;
                if let Some((f, q)) = left_hand_of(&s) {
                    tracked +=
                        u64::from(f & point_flags::ACTIVE != 0 && f & point_flags::HELD == 0);
                    held += u64::from(f & point_flags::ACTIVE != 0 && f & point_flags::HELD != 0);
                    inactive += u64::from(f & point_flags::ACTIVE == 0);
                    seq = seq.max(q);
                }
            }
            None => std::thread::sleep(Duration::from_micros(200)),
        }
    }
    eprintln!(
        "200 ms of delay: the hand tracked in {tracked} of {steps} steps ({held} held, \
         {inactive} inactive)"
    );
    testkit::figure!(
        "network.delay_tracked",
        format!("{:.1} %", 100.0 * tracked as f64 / steps as f64)
    );
    proxy.set(Fault::Pass);
    seq = tracking(&mut every, seq, "the delay removed");

    // Outages (what, seconds): the hand holds then fades, the frames of the outage are not
    // replayed at the heal, the bridges go on by themselves.
    let mut reconnect = Vec::new();
    for (name, outage_s) in [("stall", 2.0), ("throttle", 3.0), ("partition", 5.0)] {
        let _ = every.latest();
        let start = Instant::now();
        match name {
            "stall" => proxy.set(Fault::Stall),
            "throttle" => proxy.set(Fault::Throttle(60_000.0)),
            _ => ns.link_a(false),
        }
        // Throttled, late frames still trickle in while the hand is held (each fresh within the
        // age bound, behind the service's latency estimate) until the queue makes them stale: the
        // hand fades, on the last frame it had.
        let ending = if name == "throttle" {
            Ending::Trickle
        } else {
            Ending::Stop
        };
        let held = held_then_faded(&mut every, name, ending);
        assert!(held >= seq, "{name}: held on {held}, after {seq}");
        let faded_after = start.elapsed();
        let heal_at = start + Duration::from_secs_f64(outage_s);
        while Instant::now() < heal_at {
            let _ = every.latest();
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = every.latest();
        match name {
            "partition" => ns.link_a(true),
            _ => proxy.set(Fault::Pass),
        }
        let healed = Instant::now();
        let (fresh, after) = first_fresh(&mut every, held, healed, name);
        // The first frame the body follows after the heal is at most the bound on a frame's age
        // (and a second of the hold's and the scheduling's margin) older than the heal: the missed
        // seconds are skipped, where a replay would follow the frame after the held one.
        let skipped_s = (fresh - held) as f64 / MOCAP_HZ;
        eprintln!(
            "{name} of {outage_s} s: held on frame {held}, faded {:.0} ms after the fault; \
             after the heal the hand followed frame {fresh} ({skipped_s:.2} s of frames later) \
             {:.0} ms after it",
            faded_after.as_secs_f64() * 1e3,
            after.as_secs_f64() * 1e3
        );
        assert!(
            skipped_s >= outage_s - MAX_AGE_S - 1.0,
            "{name}: after the heal the body followed frame {fresh}, {skipped_s:.2} s after the \
             frame it held ({held}): it replayed the {outage_s} s it missed"
        );
        seq = tracking(&mut every, fresh, name);
        let ms = |d: Duration| format!("{:.0} ms", d.as_secs_f64() * 1e3);
        testkit::figure!(&format!("network.{name}_faded_ms"), ms(faded_after));
        testkit::figure!(&format!("network.{name}_reconnect_ms"), ms(after));
        testkit::figure!(
            &format!("network.{name}_skipped_s"),
            format!("{skipped_s:.2} s")
        );
        reconnect.push((name, after));
    }

    // Connections reset: the room's bridge dials again by itself; the time is from the cut to the
    // first frame the hand follows that came through the new connection.
    let before = proxy.accepted.load(Ordering::Relaxed);
    let cut = Instant::now();
    proxy.reset();
    wait_for("the room's bridge dialling again", BOUND, || {
        (proxy.accepted.load(Ordering::Relaxed) > before).then_some(())
    });
    let now = every
        .latest()
        .unwrap()
        .and_then(|a| left_hand_of(&a))
        .map_or(seq, |(_, q)| q);
    let (fresh, after) = first_fresh(&mut every, now, cut, "reset");
    eprintln!(
        "connections reset: the hand followed frame {fresh} {:.0} ms after",
        after.as_secs_f64() * 1e3
    );
    tracking(&mut every, fresh, "after the reset");
    testkit::figure!(
        "network.reset_reconnect_ms",
        format!("{:.0} ms", after.as_secs_f64() * 1e3)
    );
    reconnect.push(("reset", after));

    // Accounting: the room's frames, each one published at the service's host, stale or lost.
    let (_, _, mocap_err) = b.stop(mocap);
    std::thread::sleep(Duration::from_secs(1));
    let (sb, _, err_b) = b.stop(bridge_b);
    let (sa, _, err_a) = a.stop(bridge_a);
    assert!(
        sa.success() && sb.success(),
        "{err_a}\n{err_b}\n{mocap_err}"
    );
    stop.store(true, Ordering::Relaxed);
    checker.join().unwrap();
    let (ca, cb) = (carried(&err_a), carried(&err_b));
    eprintln!("service's bridge {ca:?}\nroom's bridge {cb:?}");
    let sent = cb["mocap_out"];
    let accounted = ca["mocap_in"] + ca["stale"] + ca["mocap_lost"] + ca["malformed"];
    // (Frames sent before the first one the service's bridge received are not a gap it sees:
    // those of the moment its subscription reached the room.)
    assert!(
        accounted <= sent && sent - accounted <= 12,
        "the room sent {sent} frames, the service's bridge accounts for {accounted}: {err_a}"
    );
    assert!(
        ca["stale"] > 0,
        "no frame of a backlog judged stale: {err_a}"
    );
    assert_eq!(ca["malformed"], 0, "{err_a}");
    let (checked, wrong, first) = seen.lock().unwrap().clone();
    assert!(checked > 10_000, "{checked} commands checked");
    assert_eq!(wrong, 0, "{wrong} wrong commands of {checked}: {first:?}");
    let grouped = crate::support::grouped;
    testkit::figure!("network.frames_sent", grouped(sent));
    testkit::figure!("network.frames_used", grouped(ca["mocap_in"]));
    testkit::figure!("network.frames_stale", grouped(ca["stale"]));
    testkit::figure!("network.frames_lost", grouped(ca["mocap_lost"]));
    testkit::figure!("network.commands_checked", grouped(checked));
    let d = diagnostics_until(&mut diag_b, "the service's last Diagnostics", BOUND, |_| {
        true
    });
    assert_eq!(d.nonfinite_outputs, 0);
    eprintln!(
        "frames: {sent} sent, {} used, {} stale, {} lost; {checked} commands checked, 0 wrong; \
         reconnection after the heal {reconnect:?}",
        ca["mocap_in"], ca["stale"], ca["mocap_lost"]
    );
    drop((every, diag_b, proxy));
    a.stop(device);
    a.stop(serve);
    assert!(a.leftover_files().is_empty(), "{:?}", a.leftover_files());
    assert!(b.leftover_files().is_empty(), "{:?}", b.leftover_files());
}
