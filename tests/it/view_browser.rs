//! `manikin view` in a real browser: `serve`, `device-sim` and `view` run as real processes, Debian's
//! headless chromium loads the page through chromedriver (W3C WebDriver, `fantoccini`), and the
//! test reads the page's own state (`window.manikinView`) with JavaScript: frames drawn, the
//! drawn right hand against the AvatarState this test reads itself, the keys. A second test kills
//! the viewer mid-stream and counts the service's ticks by its own sequence numbers.
//!
//! Without chromium the tests print why and pass, unless CI is set: there a missing browser is a
//! failure (`.ci/run` installs `chromium` and `chromium-driver`).

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::support::{diagnostics_until, serial, wait_for, Instance, BOUND};
use client::Reader;
use fantoccini::{Client, ClientBuilder};
use serde_json::{json, Value};
use shm_types::{AvatarState, DeviceState, Diagnostics};

/// Frames the page must draw (issue 15: "at least 30 frames in 2 s").
const FRAMES: u64 = 30;
/// Least ticks per driver sample that counts as keeping the rate.
const MIN_PACE: f64 = 0.5;
/// How far the drawn right hand may be from the AvatarState it was drawn from, m.
const HAND_TOLERANCE_M: f64 = 1e-3;

/// The browser and its driver, if installed: `None` (with the reason printed) only when CI is
/// unset; under CI a missing browser fails the test.
fn browser() -> Option<(PathBuf, PathBuf)> {
    let find = |names: &[&str]| {
        names.iter().find_map(|n| {
            std::env::var_os("PATH").and_then(|p| {
                std::env::split_paths(&p)
                    .map(|d| d.join(n))
                    .find(|f| f.is_file())
            })
        })
    };
    let chromium = find(&["chromium", "chromium-browser", "google-chrome"]);
    let driver = find(&["chromedriver"]);
    match (chromium, driver) {
        (Some(c), Some(d)) => Some((c, d)),
        _ => {
            let ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false");
            assert!(
                !ci,
                "CI is set but chromium or chromedriver is not on PATH: .ci/run installs them \
                 (apt-get install -y chromium chromium-driver)"
            );
            eprintln!(
                "SKIPPED: chromium and chromedriver are not installed (apt-get install -y chromium \
                 chromium-driver); this test runs them under CI"
            );
            None
        }
    }
}

/// chromedriver started in the tests' temporary directory, and a one-thread runtime to drive it.
fn driver_and_runtime(chromedriver: &Path) -> (Driver, tokio::runtime::Runtime) {
    let tmp = Path::new(env!("CARGO_TARGET_TMPDIR")).to_path_buf();
    let driver = Driver::start(chromedriver, &tmp);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    (driver, rt)
}

/// A free TCP port of 127.0.0.1 (bound and released; the process given it binds it again).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_listening(port: u16, what: &str) {
    wait_for(what, BOUND, || {
        TcpStream::connect(("127.0.0.1", port)).ok().map(|_| ())
    });
}

/// chromedriver as a child, SIGKILLed (it and its browser) on drop.
struct Driver {
    child: Child,
    port: u16,
    profile: PathBuf,
}

impl Driver {
    fn start(driver: &Path, dir: &Path) -> Driver {
        let port = free_port();
        let child = Command::new(driver)
            .arg(format!("--port={port}"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        wait_listening(port, "chromedriver listening");
        let profile = dir.join(format!("chromium-profile-{port}"));
        Driver {
            child,
            port,
            profile,
        }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        // A session a failed test did not close leaves its browser running: end the processes
        // started with this test's own profile directory (no other process names it).
        let mark = format!("--user-data-dir={}", self.profile.display());
        for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
                continue;
            };
            let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
            if cmdline.split(|b| *b == 0).any(|a| a == mark.as_bytes()) {
                // SAFETY: SIGKILL to a browser process this test started (found by its profile).
                unsafe { libc::kill(pid, libc::SIGKILL) };
            }
        }
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

/// A headless chromium session on `driver`. WebGL runs on SwiftShader, which Chromium enables only
/// when asked (`--enable-unsafe-swiftshader`); the page sees a software rasteriser and draws at half
/// resolution without multisampling.
async fn session(driver: &Driver, chromium: &Path) -> Client {
    let caps = json!({
        "browserName": "chrome",
        "goog:chromeOptions": {
            "binary": chromium,
            "args": [
                "--headless=new",
                "--no-sandbox",
                "--disable-dev-shm-usage",
                // WebGL on SwiftShader in the renderer, software compositing: measured 42 frames
                // a second on the 2-core VM, against 17 with SwiftShader in a GPU process.
                "--disable-gpu",
                "--enable-unsafe-swiftshader",
                "--window-size=1024,768",
                // An automated window is never in front: keep its frames and timers at full rate.
                "--disable-background-timer-throttling",
                "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows",
                format!("--user-data-dir={}", driver.profile.display()),
            ],
        },
    });
    let caps = match caps {
        Value::Object(m) => m,
        _ => unreachable!(),
    };
    ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(&format!("http://127.0.0.1:{}", driver.port))
        .await
        .unwrap()
}

/// Evaluates `expr` in the page and returns its value.
async fn js(c: &Client, expr: &str) -> Value {
    c.execute(&format!("return {expr};"), vec![]).await.unwrap()
}

/// Polls `expr` in the page every 20 ms until it is `true` (bounded by [`BOUND`]).
async fn page_until(c: &Client, what: &str, expr: &str) {
    let end = std::time::Instant::now() + BOUND;
    loop {
        if js(c, expr).await == Value::Bool(true) {
            return;
        }
        let state = js(c, "JSON.stringify(window.manikinView || null)").await;
        assert!(
            std::time::Instant::now() < end,
            "timed out after {BOUND:?} waiting for {what}; page state: {state}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn v3(v: &Value) -> [f64; 3] {
    let a = v.as_array().unwrap_or_else(|| panic!("not a point: {v}"));
    [0, 1, 2].map(|i| a[i].as_f64().unwrap())
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The right hand's link and its index among the control points, as the service sets them up.
fn right_hand() -> (usize, usize) {
    let model = engine::model::anthropometry::default_manikin(1.75, 75.0).unwrap();
    let config = engine::step::StepConfig::default_for(&model);
    let k = config
        .control_points
        .iter()
        .position(|p| p.name == "right_hand")
        .unwrap();
    (model.link_index(&config.control_points[k].link).unwrap(), k)
}

/// The right hand (link origin, control point) of every AvatarState this thread catches, by seq.
type Hands = Arc<Mutex<BTreeMap<u64, ([f64; 3], [f64; 3])>>>;

fn record_hands(inst: &Instance, stop: Arc<AtomicBool>) -> (Hands, std::thread::JoinHandle<()>) {
    let (link, point) = right_hand();
    let hands: Hands = Arc::default();
    let domain = inst.domain();
    let h = hands.clone();
    let t = std::thread::spawn(move || {
        let mut r = Reader::<AvatarState>::attach(
            &domain,
            shm_types::topology::AVATAR_STATE,
            "view-test-hands",
        )
        .unwrap();
        while !stop.load(Ordering::Relaxed) {
            if let Some(a) = r.latest().unwrap() {
                let mut m = h.lock().unwrap();
                m.insert(
                    a.seq,
                    (a.links[link].position_m, a.points[point].pose.position_m),
                );
                while m.len() > 20_000 {
                    m.pop_first();
                }
            }
            std::thread::sleep(Duration::from_micros(400));
        }
    });
    (hands, t)
}

/// The page's frame rate, the drawn right hand, a screenshot, and the keys; for `renderer`
/// ("webgl": the default page, "canvas2d": the fallback forced by `?renderer=canvas2d`).
async fn check_page(
    c: &Client,
    url: &str,
    renderer: &str,
    hands: &Hands,
    diag: &mut Reader<Diagnostics>,
) {
    let (hand_link, _) = right_hand();
    let page = if renderer == "webgl" {
        url.to_string()
    } else {
        format!("{url}?renderer=canvas2d")
    };
    c.goto(&page).await.unwrap();
    page_until(
        c,
        "the first frame drawn",
        "window.manikinView && manikinView.frames >= 1",
    )
    .await;
    assert_eq!(
        js(c, "manikinView.renderer").await,
        json!(renderer),
        "renderer; page error: {}",
        js(c, "manikinView.error").await
    );
    assert_eq!(js(c, "manikinView.rightHandLink").await, json!(hand_link));
    if renderer == "webgl" {
        assert_eq!(
            js(c, "manikinView.softwareGL").await,
            json!(true),
            "SwiftShader"
        );
    }

    // Frames: at least FRAMES drawn, each from a new AvatarState, at the page's rate.
    let before = js(c, "[manikinView.frames, manikinView.framesReceived, performance.now(), manikinView.animationFrames, manikinView.renderMs]").await;
    let ticks0 = diag.latest().unwrap().map(|d| d.ticks);
    let goal = before[0].as_u64().unwrap() + FRAMES;
    // The page is left alone for 2 s (a WebDriver command in flight holds its main thread), then
    // must have drawn 30 frames, or draw them within the bound (a slow moment of the machine).
    tokio::time::sleep(Duration::from_secs(2)).await;
    let after = js(c, "[manikinView.frames, manikinView.framesReceived, performance.now(), manikinView.animationFrames, manikinView.renderMs]").await;
    let ticks1 = diag.latest().unwrap().map(|d| d.ticks);
    let drawn = after[0].as_u64().unwrap() - before[0].as_u64().unwrap();
    let received = after[1].as_u64().unwrap() - before[1].as_u64().unwrap();
    let ms = after[2].as_f64().unwrap() - before[2].as_f64().unwrap();
    let animation = after[3].as_u64().unwrap() - before[3].as_u64().unwrap();
    eprintln!(
        "{renderer}: {drawn} frames drawn in {ms:.0} ms of the page's clock ({:.1} fps), {received} received, {animation} animation frames, a render takes {:.1} ms",
        drawn as f64 * 1e3 / ms,
        after[4].as_f64().unwrap()
    );
    page_until(
        c,
        "30 frames drawn",
        &format!("manikinView.frames >= {goal}"),
    )
    .await;
    // Never more than 60 Hz (a slow machine only sends fewer), never one message per tick.
    assert!(
        received as f64 <= 60.0 * ms * 1e-3 + 2.0,
        "{received} frames in {ms} ms: above 60 Hz"
    );
    if let (Some(t0), Some(t1)) = (ticks0, ticks1) {
        assert!(
            received < (t1 - t0) / 5,
            "{received} frames for {} ticks",
            t1 - t0
        );
    }

    // The drawn right hand, read back from what the renderer drew, against the AvatarState of the
    // same seq as this test's own reader caught it.
    let end = std::time::Instant::now() + BOUND;
    let (seq, link_err, point_err, z) = loop {
        let s = js(c, "[manikinView.drawnSeq, manikinView.drawnRightHandLink, manikinView.drawnRightHandPoint]").await;
        let seq = s[0].as_u64().unwrap();
        if let Some((link, point)) = hands.lock().unwrap().get(&seq).copied() {
            break (seq, dist(v3(&s[1]), link), dist(v3(&s[2]), point), link[2]);
        }
        assert!(
            std::time::Instant::now() < end,
            "no AvatarState of a drawn seq caught"
        );
        tokio::time::sleep(Duration::from_millis(7)).await;
    };
    eprintln!(
        "{renderer}: seq {seq}: drawn right hand {:.3} mm (link) and {:.3} mm (control point) from the AvatarState",
        link_err * 1e3,
        point_err * 1e3
    );
    assert!(
        z > 0.5,
        "the hand's link at z = {z}: not the standing manikin's hand"
    );
    assert!(
        link_err <= HAND_TOLERANCE_M,
        "drawn hand link {link_err} m off"
    );
    assert!(
        point_err <= HAND_TOLERANCE_M,
        "drawn hand point {point_err} m off"
    );

    // The task panel (the viewer is given the workshop, `--contacts`): RULA of the standing
    // manikin, its worst joint load within the strength table, its clearance to the workshop.
    page_until(
        c,
        "the task panel",
        "manikinView.assessment && manikinView.assessment.rula >= 1 && manikinView.assessment.clearance !== null",
    )
    .await;
    let a = js(c, "manikinView.assessment").await;
    eprintln!("{renderer}: task panel {a}");
    assert!((1..=7).contains(&a["rula"].as_u64().unwrap()), "{a}");
    let share = a["load"]["share"].as_f64().unwrap();
    assert!(share.is_finite() && share < 1.0, "{a}");
    assert!(a["clearance"]["m"].as_f64().unwrap().is_finite(), "{a}");
    let hud = js(c, "document.getElementById('hud').textContent").await;
    assert!(hud.as_str().unwrap().contains("task: RULA"), "{hud}");
    let png = c.screenshot().await.unwrap();
    assert!(png.starts_with(b"\x89PNG"), "a PNG screenshot");
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("view_browser_{renderer}.png"));
    std::fs::write(&shot, &png).unwrap();
    eprintln!(
        "{renderer}: screenshot {} ({} bytes)",
        shot.display(),
        png.len()
    );

    // Keys: p pauses (no new frame is drawn, but the one already asked for), p again resumes;
    // f follows the pelvis.
    let body = c.find(fantoccini::Locator::Css("body")).await.unwrap();
    body.send_keys("p").await.unwrap();
    page_until(c, "paused", "manikinView.paused === true").await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let f0 = js(c, "manikinView.frames").await.as_u64().unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let f1 = js(c, "manikinView.frames").await.as_u64().unwrap();
    assert!(f1 <= f0 + 1, "paused, yet {} frames were drawn", f1 - f0);
    body.send_keys("p").await.unwrap();
    page_until(
        c,
        "drawing again after the pause",
        &format!("manikinView.frames > {}", f1 + 2),
    )
    .await;
    body.send_keys("f").await.unwrap();
    page_until(c, "following the pelvis", "manikinView.follow === true").await;
}

#[test]
fn the_page_draws_the_live_manikin_30_frames_and_the_right_hand_within_1_mm_in_webgl_and_canvas2d()
{
    let Some((chromium, chromedriver)) = browser() else {
        return;
    };
    let _g = serial();
    let inst = Instance::new("viewpage", Duration::from_secs(240));
    inst.spawn("serve", &["serve", "--contacts"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    inst.spawn("device-sim", &["device-sim"]);
    diagnostics_until(&mut diag, "the driver connected", BOUND, |d| {
        d.device_connected == 1
    });
    let port = free_port();
    let bind = format!("127.0.0.1:{port}");
    let view = inst.spawn("view", &["view", "--contacts", "--bind", &bind]);
    wait_listening(port, "manikin view listening");
    let stop = Arc::new(AtomicBool::new(false));
    let (hands, recorder) = record_hands(&inst, stop.clone());

    let (driver, rt) = driver_and_runtime(&chromedriver);
    rt.block_on(async {
        let c = session(&driver, &chromium).await;
        let url = format!("http://{bind}/");
        check_page(&c, &url, "webgl", &hands, &mut diag).await;
        check_page(&c, &url, "canvas2d", &hands, &mut diag).await;
        // The vendored three.js is served with its licence.
        c.goto(&format!("{url}three/LICENSE")).await.unwrap();
        let text = js(&c, "document.body.innerText").await;
        assert!(
            text.as_str().unwrap().contains("three.js authors"),
            "{text}"
        );
        c.close().await.unwrap();
    });
    drop(driver);
    stop.store(true, Ordering::Relaxed);
    recorder.join().unwrap();
    let (status, _, err) = inst.stop(view);
    assert!(status.success(), "view ended with {status}: {err}");
}

/// Ticks (the service's own `Diagnostics::ticks`) and driver samples (`DeviceState::seq`) over the
/// next `samples` driver samples.
fn pace(
    diag: &mut Reader<Diagnostics>,
    states: &mut Reader<DeviceState>,
    what: &str,
    samples: u64,
) -> (u64, u64) {
    let d0 = diagnostics_until(diag, what, BOUND, |_| true);
    let s0 = wait_for(what, BOUND, || states.latest().unwrap()).seq;
    let s1 = wait_for(what, BOUND, || {
        states.latest().unwrap().filter(|s| s.seq >= s0 + samples)
    })
    .seq;
    let d1 = diagnostics_until(diag, what, BOUND, |d| d.seq > d0.seq);
    (d1.ticks - d0.ticks, s1 - s0)
}

/// A viewer that stops reading (SIGSTOP) and then is killed (SIGKILL) in the middle of streaming
/// to a page costs the loop nothing: the service's own tick counter keeps pace with the driver's
/// sample counter (both 1 kHz, each on its own clock), and housekeeping removes the dead viewer's
/// nodes.
#[test]
fn a_viewer_that_stops_reading_or_is_killed_mid_stream_leaves_the_service_at_its_rate() {
    let Some((chromium, chromedriver)) = browser() else {
        return;
    };
    let _g = serial();
    let inst = Instance::new("viewkill", Duration::from_secs(180));
    let serve = inst.spawn("serve", &["serve", "--cleanup-interval-ms", "200"]);
    let domain = inst.domain();
    let mut diag = Reader::<Diagnostics>::diagnostics(&domain).unwrap();
    let mut states = Reader::<DeviceState>::device_state(&domain).unwrap();
    diagnostics_until(&mut diag, "the service running", BOUND, |_| true);
    inst.spawn("device-sim", &["device-sim"]);
    diagnostics_until(&mut diag, "the driver connected", BOUND, |d| {
        d.device_connected == 1
    });
    // The nodes before the viewer (the service's, the driver's, this test's readers).
    let before = client::domain::node_census(domain.prefix()).expect("list the nodes");
    let port = free_port();
    let bind = format!("127.0.0.1:{port}");
    let view = inst.spawn("view", &["view", "--bind", &bind]);
    wait_listening(port, "manikin view listening");

    let (driver, rt) = driver_and_runtime(&chromedriver);
    let c = rt.block_on(async {
        let c = session(&driver, &chromium).await;
        c.goto(&format!("http://{bind}/")).await.unwrap();
        page_until(
            &c,
            "frames streaming",
            "window.manikinView && manikinView.frames >= 10",
        )
        .await;
        c
    });
    let viewing = client::domain::node_census(domain.prefix()).expect("list the nodes");
    assert!(
        viewing.alive > before.alive,
        "the viewer's nodes are listed: {before:?} then {viewing:?}"
    );
    let streaming = pace(&mut diag, &mut states, "pace while the page streams", 2000);
    inst.signal(view, libc::SIGSTOP);
    let stopped = pace(
        &mut diag,
        &mut states,
        "pace while the viewer stops reading",
        2000,
    );
    inst.signal(view, libc::SIGCONT);
    rt.block_on(async {
        let f = js(&c, "manikinView.frames").await.as_u64().unwrap();
        page_until(
            &c,
            "frames again after SIGCONT",
            &format!("manikinView.frames > {f}"),
        )
        .await;
    });
    let cleaned_before = diag.latest().unwrap().map_or(0, |d| d.dead_nodes_cleaned);
    inst.signal(view, libc::SIGKILL);
    let _ = inst.finish(view, BOUND);
    let killed = pace(
        &mut diag,
        &mut states,
        "pace after the viewer was killed",
        2000,
    );
    // The service's housekeeping (every 200 ms here) and the driver's (every second) both remove
    // dead nodes, whichever comes first: the claim is that nothing of the viewer stays listed.
    // (Not `wait_for`: the message says what stayed, nodes dead or in neither state.)
    let removed = Instant::now();
    let after = loop {
        let now = client::domain::node_census(domain.prefix());
        if now == Some(before) {
            break before;
        }
        assert!(
            removed.elapsed() < BOUND,
            "the dead viewer's nodes not removed within {BOUND:?}: before the viewer {before:?}, \
             viewing {viewing:?}, now {now:?}"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let d = diagnostics_until(&mut diag, "diagnostics", BOUND, |_| true);
    rt.block_on(async { c.close().await.unwrap() });
    drop(driver);
    eprintln!(
        "ticks per driver sample: streaming {}/{}, viewer stopped {}/{}, viewer killed {}/{}; nodes {before:?}, viewing {viewing:?}, after {after:?}; the service removed {} dead nodes",
        streaming.0, streaming.1, stopped.0, stopped.1, killed.0, killed.1, d.dead_nodes_cleaned.saturating_sub(cleaned_before)
    );
    assert!(inst.running(serve), "the service must survive the viewer");
    for (when, (ticks, samples)) in [
        ("streaming", streaming),
        ("stopped", stopped),
        ("killed", killed),
    ] {
        // A publisher held back by its reader would lose whole stretches of ticks; a noisy VM
        // loses a few percent (measured 0.94 to 1.0 under a parallel build).
        let r = ticks as f64 / samples as f64;
        assert!(
            r >= MIN_PACE,
            "{when}: {ticks} ticks for {samples} driver samples: the service fell behind its rate"
        );
    }
}

/// The status line's code of one HTTP request to `127.0.0.1:port` (`extra`: more header lines).
fn http_status(port: u16, path: &str, extra: &str) -> u16 {
    use std::io::{Read, Write};
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{extra}Connection: close\r\n\r\n"
    )
    .unwrap();
    let mut head = [0u8; 12];
    s.read_exact(&mut head).unwrap();
    std::str::from_utf8(&head[9..12]).unwrap().parse().unwrap()
}

/// A viewer bound beyond loopback (`--bind 0.0.0.0:PORT`) prints its page's URL with a random
/// access token, and refuses the page and the live stream to a request without it or with a wrong
/// one (403, counted and said at exit); with it, the page loads and the WebSocket upgrades. A
/// viewer on loopback needs no token.
#[test]
fn a_viewer_beyond_loopback_serves_only_requests_with_its_token() {
    use std::io::BufRead;
    let _g = serial();
    let inst = Instance::new("viewtoken", Duration::from_secs(120));
    let serve = inst.spawn("serve", &["serve"]);
    let port = free_port();
    let mut view = Command::new(env!("CARGO_BIN_EXE_manikin"))
        .args(["view", "--quiet", "--bind", &format!("0.0.0.0:{port}")])
        .args(["--prefix", inst.domain().prefix()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut url = String::new();
    std::io::BufReader::new(view.stdout.take().unwrap())
        .read_line(&mut url)
        .unwrap();
    let token = url
        .trim()
        .split_once("?token=")
        .map(|(_, t)| t.to_string())
        .unwrap_or_else(|| panic!("no token in the printed URL {url:?}"));
    assert_eq!(token.len(), 32, "{url}");
    wait_listening(port, "manikin view listening");
    let upgrade = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\
                   Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    assert_eq!(http_status(port, "/", ""), 403);
    assert_eq!(http_status(port, "/?token=0123", ""), 403);
    assert_eq!(http_status(port, "/ws", upgrade), 403);
    let wrong: String = token.chars().rev().collect();
    assert_eq!(
        http_status(port, &format!("/ws?token={wrong}"), upgrade),
        403
    );
    assert_eq!(http_status(port, &format!("/?token={token}"), ""), 200);
    assert_eq!(
        http_status(port, &format!("/ws?token={token}"), upgrade),
        101
    );
    // The page opened with the token passes it on to its stream: frames are drawn.
    if let Some((chromium, chromedriver)) = browser() {
        let (driver, rt) = driver_and_runtime(&chromedriver);
        rt.block_on(async {
            let c = session(&driver, &chromium).await;
            c.goto(&format!("http://127.0.0.1:{port}/?token={token}"))
                .await
                .unwrap();
            page_until(
                &c,
                "frames through the token's stream",
                "window.manikinView && manikinView.frames >= 3",
            )
            .await;
            c.close().await.unwrap();
        });
    }
    // SAFETY: signalling our own child.
    unsafe { libc::kill(view.id() as i32, libc::SIGINT) };
    let out = view.wait_with_output().unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("refused 4 requests"), "{err}");
    // On loopback: no token.
    let port = free_port();
    let bind = format!("127.0.0.1:{port}");
    let local = inst.spawn("view", &["view", "--bind", &bind]);
    wait_listening(port, "manikin view on loopback");
    assert_eq!(http_status(port, "/", ""), 200);
    assert_eq!(http_status(port, "/ws", upgrade), 101);
    let _ = inst.stop(local);
    let _ = inst.stop(serve);
}
