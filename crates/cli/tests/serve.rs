//! End-to-end tests of `detr-pose serve`: the built binary started on an ephemeral loopback port,
//! driven by a real HTTP client (reqwest) and, for what a client library refuses to send (header
//! bombs), by raw TCP. Each test is bounded in time by the client's timeout and the helpers' waits.
//!
//! - `/v1/detect` and `/v1/pose` answer what `predict` and `pose3d --json` write for the same files;
//! - 32 concurrent requests each get their sequential answer, and `/metrics` shows batches above 1;
//! - a queue of 1 under a burst answers 503 with `Retry-After` and nothing else but 200;
//! - over 200 malformed or hostile requests get only 4xx or 503, the service stays up, and its peak
//!   resident memory stays bounded (printed);
//! - the bearer token; SIGTERM while requests are in flight.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use reqwest::blocking::{Client, multipart};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_detr-pose");

fn detr_pose(args: &[&str], dir: &Path) -> Output {
    Command::new(BIN)
        .args(args)
        .current_dir(dir)
        .env_remove("DETR_POSE_DEVICE")
        .output()
        .expect("the binary runs")
}

fn assert_success(output: &Output, what: &str) {
    assert!(
        output.status.success(),
        "{what} failed: {}\n{}",
        String::from_utf8_lossy(&output.stderr),
        String::from_utf8_lossy(&output.stdout)
    );
}

/// `generate` of 4 bins of 5 and 10 objects, 320x240, into `dir/data`; the image files and their
/// depth files, in id order.
fn generate(dir: &Path) -> Vec<(PathBuf, PathBuf)> {
    let output = detr_pose(
        &[
            "generate",
            "--out",
            "data",
            "--images",
            "4",
            "--objects",
            "5,10",
            "--width",
            "320",
            "--height",
            "240",
            "--seed",
            "11",
        ],
        dir,
    );
    assert_success(&output, "generate");
    let data = dir.join("data");
    let coco: Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("annotations.json")).unwrap())
            .unwrap();
    coco["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|image| {
            let file = image["file_name"].as_str().unwrap();
            let rgb = if file.starts_with("images/") {
                data.join(file)
            } else {
                data.join("images").join(file)
            };
            (rgb, data.join(image["depth_file"].as_str().unwrap()))
        })
        .collect()
}

/// A running `detr-pose serve`, killed when dropped.
struct Server {
    child: Child,
    base: String,
    log: Arc<Mutex<String>>,
}

impl Server {
    /// Starts `serve --bind 127.0.0.1:0 EXTRA...` and waits (at most 3 minutes) until it is ready.
    /// Unless EXTRA sets one, the deadline is 10 minutes: the tests share two cores, and only the
    /// deadline's own test is about time.
    fn start(extra: &[&str]) -> Server {
        let deadline: &[&str] = if extra.contains(&"--timeout-ms") {
            &[]
        } else {
            &["--timeout-ms", "600000"]
        };
        let mut child = Command::new(BIN)
            .args(["serve", "--bind", "127.0.0.1:0"])
            .args(deadline)
            .args(extra)
            .env_remove("DETR_POSE_DEVICE")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the binary starts");
        let stderr = child.stderr.take().unwrap();
        let log = Arc::new(Mutex::new(String::new()));
        let (address_tx, address_rx) = mpsc::channel();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if let Some(at) = line.find("listening on http://") {
                    let rest = &line[at + "listening on http://".len()..];
                    let address: String = rest.chars().take_while(|c| !c.is_whitespace()).collect();
                    let _ = address_tx.send(address);
                }
                let mut log = sink.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        let address = match address_rx.recv_timeout(Duration::from_secs(60)) {
            Ok(address) => address,
            Err(_) => {
                let _ = child.kill();
                panic!("the server did not listen: {}", log.lock().unwrap());
            }
        };
        let server = Server {
            child,
            base: format!("http://{address}"),
            log,
        };
        let client = client();
        let start = Instant::now();
        loop {
            if let Ok(response) = client.get(server.url("/readyz")).send()
                && response.status() == 200
            {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(180),
                "not ready after 3 minutes: {}",
                server.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        server
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn address(&self) -> &str {
        self.base.trim_start_matches("http://")
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Peak resident memory so far, KiB (`VmHWM`).
    fn peak_rss_kib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        status
            .lines()
            .find_map(|line| line.strip_prefix("VmHWM:"))
            .and_then(|value| value.trim().trim_end_matches("kB").trim().parse().ok())
            .expect("VmHWM in /proc/PID/status")
    }

    /// Sends SIGTERM.
    fn terminate(&self) {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Waits (at most `limit`) for the process to exit.
    fn wait(&mut self, limit: Duration) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(start.elapsed() < limit, "still running: {}", self.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Whether the process still runs.
    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn client() -> Client {
    Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

fn post_png(
    client: &Client,
    server: &Server,
    path: &str,
    bytes: Vec<u8>,
) -> reqwest::blocking::Response {
    client
        .post(server.url(path))
        .header("content-type", "image/png")
        .body(bytes)
        .send()
        .expect("an answer")
}

fn json(response: reqwest::blocking::Response) -> Value {
    let status = response.status();
    let text = response.text().unwrap();
    assert_eq!(status, 200, "{text}");
    serde_json::from_str(&text).unwrap()
}

/// Asserts `a` and `b` are the same JSON up to `tolerance` on numbers, ignoring object keys in
/// `skip` at any depth.
fn assert_close(a: &Value, b: &Value, tolerance: f64, skip: &[&str], at: &str) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= tolerance, "{at}: {x} vs {y}");
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: lengths");
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                assert_close(x, y, tolerance, skip, &format!("{at}[{i}]"));
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            let keys = |m: &serde_json::Map<String, Value>| {
                m.keys()
                    .filter(|k| !skip.contains(&k.as_str()))
                    .cloned()
                    .collect::<Vec<_>>()
            };
            assert_eq!(keys(x), keys(y), "{at}: keys");
            for key in keys(x) {
                assert_close(&x[&key], &y[&key], tolerance, skip, &format!("{at}.{key}"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// The keys the service adds to a file's list, and the names that differ by how the image came.
const SERVICE_ONLY: &[&str] = &[
    "model_sha256",
    "timings_ms",
    "min_visibility",
    "min_heading",
    "max_detections",
    "image",
    "depth",
    "ms",
];

#[test]
fn detect_and_pose_answer_what_predict_and_pose3d_write() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let (image, depth) = &files[0];
    let camera = dir.path().join("data/camera.json");
    // The files' answers.
    let predicted = detr_pose(
        &["predict", "--out", "predictions", image.to_str().unwrap()],
        dir.path(),
    );
    assert_success(&predicted, "predict");
    let stem = image.file_stem().unwrap().to_str().unwrap();
    let pick_list: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join(format!("predictions/{stem}.json"))).unwrap(),
    )
    .unwrap();
    let posed = detr_pose(
        &[
            "pose3d",
            "--image",
            image.to_str().unwrap(),
            "--depth",
            depth.to_str().unwrap(),
            "--camera",
            camera.to_str().unwrap(),
            "--json",
        ],
        dir.path(),
    );
    assert_success(&posed, "pose3d");
    let pose_list: Value = serde_json::from_slice(&posed.stdout).unwrap();
    assert!(
        pick_list["detections"].as_array().unwrap().len() >= 2,
        "the shipped model finds objects in a generated bin"
    );

    let server = Server::start(&[]);
    let client = client();
    let answer = json(post_png(
        &client,
        &server,
        "/v1/detect",
        std::fs::read(image).unwrap(),
    ));
    assert_eq!(answer["schema"], "detr-pose/pick-list/v1");
    assert_close(&answer, &pick_list, 1e-5, SERVICE_ONLY, "detect");
    let timings = &answer["timings_ms"];
    assert!(timings["inference"].as_f64().unwrap() > 0.0);
    assert!(timings["total"].as_f64().unwrap() >= timings["inference"].as_f64().unwrap());
    assert_eq!(timings["batch_size"], 1);

    // The same image as a multipart part, with request settings.
    let form = |name: &str| {
        multipart::Form::new().part(
            "image",
            multipart::Part::bytes(std::fs::read(image).unwrap()).file_name(name.to_string()),
        )
    };
    let limited = json(
        client
            .post(server.url("/v1/detect?max_detections=1"))
            .multipart(form("bin.png"))
            .send()
            .unwrap(),
    );
    assert_eq!(limited["image"], "bin.png");
    assert_eq!(limited["max_detections"], 1);
    assert_eq!(limited["detections"].as_array().unwrap().len(), 1);
    assert_close(
        &limited["detections"][0],
        &pick_list["detections"][0],
        1e-5,
        &[],
        "first pick",
    );
    let lower = json(
        client
            .post(server.url("/v1/detect?threshold=0.3&min_visibility=0.5"))
            .multipart(form("bin.png"))
            .send()
            .unwrap(),
    );
    assert_eq!(lower["score_threshold"], 0.3);
    for detection in lower["detections"].as_array().unwrap() {
        assert!(detection["score"].as_f64().unwrap() > 0.3);
        assert!(detection["visibility"].as_f64().unwrap() >= 0.5);
    }
    // Only the sure headings: a subset of the same list, each at least that sure.
    let sure = json(
        client
            .post(server.url("/v1/detect?threshold=0.3&min_heading=0.9"))
            .multipart(form("bin.png"))
            .send()
            .unwrap(),
    );
    assert_eq!(sure["min_heading"], 0.9);
    let all_low = json(
        client
            .post(server.url("/v1/detect?threshold=0.3"))
            .multipart(form("bin.png"))
            .send()
            .unwrap(),
    );
    let sure_list = sure["detections"].as_array().unwrap();
    let expected = all_low["detections"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["polarity"].as_f64().unwrap() >= 0.9)
        .count();
    assert_eq!(sure_list.len(), expected);
    assert!(
        sure_list
            .iter()
            .all(|d| d["polarity"].as_f64().unwrap() >= 0.9)
    );

    let form = multipart::Form::new()
        .part(
            "image",
            multipart::Part::bytes(std::fs::read(image).unwrap()).file_name("rgb.png"),
        )
        .part(
            "depth",
            multipart::Part::bytes(std::fs::read(depth).unwrap()).file_name("depth.png"),
        )
        .part(
            "camera",
            multipart::Part::bytes(std::fs::read(&camera).unwrap()),
        );
    let poses = json(
        client
            .post(server.url("/v1/pose"))
            .multipart(form)
            .send()
            .unwrap(),
    );
    assert_eq!(poses["schema"], "detr-pose/poses/v1");
    assert_close(&poses, &pose_list, 1e-5, SERVICE_ONLY, "pose");
    assert!(poses["timings_ms"]["pose"].as_f64().unwrap() >= 0.0);

    // The model's description, its id the checkpoint's SHA-256.
    let model = json(client.get(server.url("/v1/model")).send().unwrap());
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/lite/detr-pose-lite.safetensors");
    let sum = Command::new("sha256sum").arg(&shipped).output().unwrap();
    let expected = String::from_utf8_lossy(&sum.stdout);
    assert_eq!(
        model["sha256"].as_str().unwrap(),
        expected.split_whitespace().next().unwrap()
    );
    assert_eq!(answer["model_sha256"], model["sha256"]);
    assert_eq!(model["classes"][0]["name"], "bottle");
    assert_eq!(model["rotation_head"], true);
    // The description of the routes lists every one the service has.
    let openapi = json(client.get(server.url("/openapi.json")).send().unwrap());
    for route in [
        "/v1/detect",
        "/v1/pose",
        "/v1/model",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(
            openapi["paths"].get(route).is_some(),
            "{route} in openapi.json"
        );
    }
    let health = json(client.get(server.url("/healthz")).send().unwrap());
    assert_eq!(health["status"], "ok");
    let metrics = client
        .get(server.url("/metrics"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    assert!(
        metrics.contains(r#"detr_pose_http_requests_total{route="/v1/detect",status="200"} 5"#),
        "{metrics}"
    );
    assert!(metrics.contains("detr_pose_ready 1"), "{metrics}");
}

/// The count of batches and of batches of exactly one image, from `/metrics`.
fn batch_counts(metrics: &str) -> (f64, f64) {
    let value = |prefix: &str| {
        metrics
            .lines()
            .find_map(|line| line.strip_prefix(prefix))
            .and_then(|v| v.trim().parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{prefix} in {metrics}"))
    };
    (
        value("detr_pose_batch_size_count "),
        value(r#"detr_pose_batch_size_bucket{le="1.0"} "#),
    )
}

#[test]
fn concurrent_requests_batch_and_each_gets_its_sequential_answer() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let images: Vec<Vec<u8>> = files
        .iter()
        .map(|(rgb, _)| std::fs::read(rgb).unwrap())
        .collect();
    let server = Server::start(&[
        "--max-batch",
        "8",
        "--batch-wait-ms",
        "50",
        "--threshold",
        "0.3",
    ]);
    let client = client();
    let sequential: Vec<Value> = images
        .iter()
        .map(|bytes| json(post_png(&client, &server, "/v1/detect", bytes.clone())))
        .collect();
    let (before, _) = batch_counts(
        &client
            .get(server.url("/metrics"))
            .send()
            .unwrap()
            .text()
            .unwrap(),
    );
    let server = Arc::new(server);
    let threads: Vec<_> = (0..32)
        .map(|i| {
            let (server, bytes) = (server.clone(), images[i % images.len()].clone());
            std::thread::spawn(move || {
                json(post_png(&self::client(), &server, "/v1/detect", bytes))
            })
        })
        .collect();
    let answers: Vec<Value> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let mut largest_batch = 0;
    for (i, answer) in answers.iter().enumerate() {
        // A larger batch rounds its sums in another order: equal to 1e-4, not bit for bit.
        assert_close(
            answer,
            &sequential[i % images.len()],
            1e-4,
            SERVICE_ONLY,
            &format!("request {i}"),
        );
        largest_batch = largest_batch.max(answer["timings_ms"]["batch_size"].as_u64().unwrap());
    }
    let metrics = client
        .get(server.url("/metrics"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    let (batches, singles) = batch_counts(&metrics);
    let concurrent_batches = batches - before;
    eprintln!(
        "32 concurrent requests ran in {concurrent_batches} batches, the largest of {largest_batch}"
    );
    assert!(largest_batch > 1, "no batch above 1");
    assert!(
        batches > singles,
        "/metrics shows a batch above 1: {metrics}"
    );
    assert!(metrics.contains(r#"status="200"} 36"#), "{metrics}");
}

#[test]
fn a_full_queue_answers_503_with_retry_after_and_the_service_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let image = std::fs::read(&files[0].0).unwrap();
    let server = Arc::new(Server::start(&["--queue", "1", "--max-batch", "1"]));
    let threads: Vec<_> = (0..16)
        .map(|_| {
            let (server, bytes) = (server.clone(), image.clone());
            std::thread::spawn(move || {
                let response = post_png(&client(), &server, "/v1/detect", bytes);
                let retry = response
                    .headers()
                    .get("retry-after")
                    .map(|v| v.to_str().unwrap().to_string());
                let status = response.status().as_u16();
                let body: Value = serde_json::from_str(&response.text().unwrap()).unwrap();
                (status, retry, body)
            })
        })
        .collect();
    let outcomes: Vec<_> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let ok = outcomes.iter().filter(|o| o.0 == 200).count();
    let refused: Vec<_> = outcomes.iter().filter(|o| o.0 == 503).collect();
    eprintln!(
        "16 at once with a queue of 1: {ok} answered, {} refused",
        refused.len()
    );
    assert_eq!(ok + refused.len(), 16, "only 200 and 503: {outcomes:?}");
    assert!(ok >= 1 && !refused.is_empty(), "{outcomes:?}");
    for (_, retry, body) in refused {
        assert_eq!(retry.as_deref(), Some("1"));
        assert_eq!(body["error"], "queue_full");
    }
    // Still serving.
    json(post_png(&client(), &server, "/v1/detect", image));
}

#[test]
fn past_its_deadline_a_request_gets_504_and_its_job_is_not_run() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let image = std::fs::read(&files[0].0).unwrap();
    // 100 ms: less than one image takes in the network on these cores, even alone.
    let server = Arc::new(Server::start(&["--timeout-ms", "100", "--max-batch", "1"]));
    let threads: Vec<_> = (0..4)
        .map(|_| {
            let (server, bytes) = (server.clone(), image.clone());
            std::thread::spawn(move || {
                let response = post_png(&client(), &server, "/v1/detect", bytes);
                let status = response.status().as_u16();
                let body: Value = serde_json::from_str(&response.text().unwrap()).unwrap();
                (status, body)
            })
        })
        .collect();
    let outcomes: Vec<_> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    for (status, body) in &outcomes {
        assert_eq!(*status, 504, "{body}");
        assert_eq!(body["error"], "timeout");
    }
    // The jobs whose deadline passed while they waited were dropped unrun: fewer batches than
    // requests (at most the first, already in the network, ran).
    std::thread::sleep(Duration::from_millis(500));
    let metrics = client()
        .get(server.url("/metrics"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    let (batches, _) = batch_counts(&metrics);
    // The warm-up is not a batch; each request that ran is one.
    assert!(
        batches < 4.0,
        "{batches} batches ran for 4 expired requests: {metrics}"
    );
    assert!(
        metrics.contains(r#"route="/v1/detect",status="504"} 4"#),
        "{metrics}"
    );
}

/// CRC-32 (PNG's, polynomial 0xEDB88320).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in bytes {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// `png` with its header claiming `width` x `height` (CRC fixed, so only the size lies).
fn png_claiming(png: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut bytes = png.to_vec();
    // Signature (8), length (4), "IHDR" (4), then width and height.
    bytes[16..20].copy_from_slice(&width.to_be_bytes());
    bytes[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    bytes
}

/// A small deterministic generator (xorshift), so the fuzz pass is the same every run.
struct Bytes(u64);

impl Bytes {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn fill(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Sends raw bytes and reads the status line's code (0 when the server closed without one).
fn raw_request(address: &str, request: &[u8]) -> u16 {
    let mut stream = TcpStream::connect(address).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let _ = stream.write_all(request);
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer);
    let text = String::from_utf8_lossy(&answer);
    text.split_whitespace()
        .nth(1)
        .and_then(|code| code.parse().ok())
        .unwrap_or(0)
}

#[test]
fn hostile_requests_get_4xx_and_the_service_stays_up_with_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let (image, depth) = &files[0];
    let png = std::fs::read(image).unwrap();
    let depth_png = std::fs::read(depth).unwrap();
    let camera = std::fs::read(dir.path().join("data/camera.json")).unwrap();
    let jpeg = {
        let decoded = image::open(image).unwrap();
        let mut bytes = Vec::new();
        decoded
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        bytes
    };
    let server = Server::start(&["--max-body-mb", "2", "--max-megapixels", "2"]);
    let client = client();
    let mut rng = Bytes(0x9E37_79B9_7F4A_7C15);
    let mut statuses: Vec<(String, u16)> = Vec::new();
    let mut send = |what: String, request: reqwest::blocking::RequestBuilder| {
        let status = request.send().map(|r| r.status().as_u16()).unwrap_or(0);
        statuses.push((what, status));
    };
    let detect = server.url("/v1/detect");
    let pose = server.url("/v1/pose");
    for i in 0..60 {
        let length = 1 + rng.below(64 << 10);
        let body = rng.fill(length);
        let kind = ["image/png", "image/jpeg", "application/octet-stream"][i % 3];
        send(
            format!("random {i}"),
            client.post(&detect).header("content-type", kind).body(body),
        );
    }
    for i in 0..40 {
        let cut = 1 + rng.below(png.len() - 1);
        send(
            format!("png cut at {cut}"),
            client
                .post(&detect)
                .header("content-type", "image/png")
                .body(png[..cut].to_vec()),
        );
        let _ = i;
    }
    for _ in 0..30 {
        let cut = 1 + rng.below(jpeg.len() - 1);
        send(
            format!("jpeg cut at {cut}"),
            client
                .post(&detect)
                .header("content-type", "image/jpeg")
                .body(jpeg[..cut].to_vec()),
        );
    }
    for (w, h) in [
        (100_000, 100_000),
        (65_535, 1),
        (1, 65_535),
        (2_000, 2_000),
        (u32::MAX, u32::MAX),
        (0, 10),
    ] {
        send(
            format!("png claiming {w}x{h}"),
            client
                .post(&detect)
                .header("content-type", "image/png")
                .body(png_claiming(&png, w, h)),
        );
    }
    for i in 0..20 {
        let mut corrupt = png.clone();
        for _ in 0..1 + i {
            let at = 33 + rng.below(corrupt.len() - 33);
            corrupt[at] ^= 1 << rng.below(8);
        }
        send(
            format!("png with {} flipped bits", 1 + i),
            client
                .post(&detect)
                .header("content-type", "image/png")
                .body(corrupt),
        );
    }
    for kind in [
        "text/plain",
        "application/json",
        "application/x-www-form-urlencoded",
        "image/gif",
        "video/mp4",
    ] {
        send(
            format!("content type {kind}"),
            client
                .post(&detect)
                .header("content-type", kind)
                .body(png.clone()),
        );
    }
    send(
        "oversized body".into(),
        client
            .post(&detect)
            .header("content-type", "image/png")
            .body(vec![0u8; 3 << 20]),
    );
    send(
        "empty body".into(),
        client
            .post(&detect)
            .header("content-type", "image/png")
            .body(Vec::new()),
    );
    for query in [
        "threshold=2",
        "threshold=nan",
        "threshold=abc",
        "tta=sideways",
        "max_detections=0",
        "max_detections=-1",
        "min_visibility=-0.5",
        "min_heading=1.5",
        "duplicate_iou=0",
        "unknown=1",
        "threshold=0.5&threshold=0.6",
    ] {
        send(
            format!("query {query}"),
            client
                .post(format!("{detect}?{query}"))
                .header("content-type", "image/png")
                .body(png.clone()),
        );
    }
    // Multipart: wrong parts, twice the same part, a part above the body limit, no boundary.
    let part = |bytes: &[u8]| multipart::Part::bytes(bytes.to_vec());
    send(
        "multipart without image".into(),
        client
            .post(&detect)
            .multipart(multipart::Form::new().part("picture", part(&png))),
    );
    send(
        "multipart image twice".into(),
        client.post(&detect).multipart(
            multipart::Form::new()
                .part("image", part(&png))
                .part("image", part(&png)),
        ),
    );
    send(
        "multipart huge part".into(),
        client
            .post(&detect)
            .multipart(multipart::Form::new().part("image", part(&vec![7u8; 3 << 20]))),
    );
    send(
        "multipart empty".into(),
        client.post(&detect).multipart(multipart::Form::new()),
    );
    send(
        "multipart no boundary".into(),
        client
            .post(&detect)
            .header("content-type", "multipart/form-data")
            .body(png.clone()),
    );
    send(
        "multipart garbage".into(),
        client
            .post(&detect)
            .header("content-type", "multipart/form-data; boundary=xyz")
            .body(rng.fill(5000)),
    );
    for n in 0..10 {
        let mut body = Vec::new();
        for k in 0..(50 * (n + 1)) {
            body.extend_from_slice(
                format!("--b\r\nContent-Disposition: form-data; name=\"f{k}\"\r\n\r\nvalue\r\n")
                    .as_bytes(),
            );
        }
        body.extend_from_slice(b"--b--\r\n");
        send(
            format!("multipart of {} parts", 50 * (n + 1)),
            client
                .post(&detect)
                .header("content-type", "multipart/form-data; boundary=b")
                .body(body),
        );
    }
    // /v1/pose: each part wrong in turn.
    let small_depth = {
        let depth =
            image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(32, 24, image::Luma([500u16]));
        let mut bytes = Vec::new();
        depth
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        bytes
    };
    // (what, image, depth, camera)
    type PoseCase<'a> = (&'a str, Vec<u8>, Vec<u8>, Vec<u8>);
    let pose_cases: Vec<PoseCase> = vec![
        ("depth of another size", png.clone(), small_depth, camera.clone()),
        ("8-bit depth", png.clone(), png.clone(), camera.clone()),
        ("JPEG depth", png.clone(), jpeg.clone(), camera.clone()),
        ("camera not JSON", png.clone(), depth_png.clone(), b"{fx: 1".to_vec()),
        ("camera missing fields", png.clone(), depth_png.clone(), br#"{"fx": 500}"#.to_vec()),
        ("camera of another size", png.clone(), depth_png.clone(), br#"{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "width": 64, "height": 48, "depth_scale": 1}"#.to_vec()),
        ("camera with negative focal", png.clone(), depth_png.clone(), br#"{"fx": -5, "fy": 500, "cx": 1, "cy": 1, "width": 320, "height": 240, "depth_scale": 1}"#.to_vec()),
        ("truncated depth", png.clone(), depth_png[..depth_png.len() / 3].to_vec(), camera.clone()),
        ("random image", rng.fill(2000), depth_png.clone(), camera.clone()),
        ("depth claiming 100000x100000", png.clone(), png_claiming(&depth_png, 100_000, 100_000), camera.clone()),
    ];
    for (what, rgb, depth, camera) in pose_cases {
        let form = multipart::Form::new()
            .part("image", part(&rgb))
            .part("depth", part(&depth))
            .part("camera", part(&camera));
        send(format!("pose: {what}"), client.post(&pose).multipart(form));
    }
    send(
        "pose without camera".into(),
        client.post(&pose).multipart(
            multipart::Form::new()
                .part("image", part(&png))
                .part("depth", part(&depth_png)),
        ),
    );
    send(
        "pose as a PNG body".into(),
        client
            .post(&pose)
            .header("content-type", "image/png")
            .body(png.clone()),
    );
    for (method, path) in [
        ("GET", "/v1/detect"),
        ("DELETE", "/v1/model"),
        ("GET", "/nope"),
        ("POST", "/healthz"),
        ("GET", "/v1/detect/../../etc/passwd"),
        ("PUT", "/metrics"),
    ] {
        let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        send(
            format!("{method} {path}"),
            client.request(method.clone(), server.url(path)),
        );
    }
    // What a client library will not send: header bombs and broken framing, over raw TCP.
    let address = server.address().to_string();
    let big_header = format!(
        "POST /v1/detect HTTP/1.1\r\nHost: x\r\nConnection: close\r\nX-Big: {}\r\n\r\n",
        "a".repeat(1 << 20)
    );
    statuses.push((
        "1 MiB header".into(),
        raw_request(&address, big_header.as_bytes()),
    ));
    let mut many = String::from("POST /v1/detect HTTP/1.1\r\nHost: x\r\nConnection: close\r\n");
    for k in 0..20_000 {
        many.push_str(&format!("X-{k}: v\r\n"));
    }
    many.push_str("\r\n");
    statuses.push((
        "20000 headers".into(),
        raw_request(&address, many.as_bytes()),
    ));
    statuses.push(("length beyond the limit".into(), raw_request(&address, b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: image/png\r\nContent-Length: 99999999999\r\n\r\n")));
    statuses.push(("bad chunking".into(), raw_request(&address, b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: image/png\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n")));
    statuses.push(("not HTTP".into(), raw_request(&address, &rng.fill(300))));

    let total = statuses.len();
    let bad: Vec<_> = statuses
        .iter()
        .filter(|(_, status)| !(400..500).contains(status) && *status != 503)
        .collect();
    // Over raw TCP the server may close (or reset) a connection it refuses before the client has
    // read the answer: no status at all is allowed there, a 5xx nowhere.
    let declared = statuses
        .iter()
        .find(|(what, _)| what == "length beyond the limit")
        .unwrap()
        .1;
    assert_eq!(
        declared, 413,
        "a declared length above the limit is refused before any body"
    );
    let raw = ["1 MiB header", "20000 headers", "bad chunking", "not HTTP"];
    let bad: Vec<_> = bad
        .into_iter()
        .filter(|(what, status)| !(*status == 0 && raw.contains(&what.as_str())))
        .collect();
    for (what, status) in statuses
        .iter()
        .filter(|(what, _)| raw.contains(&what.as_str()))
    {
        eprintln!("raw {what}: {status}");
    }
    assert!(total >= 200, "{total} cases");
    assert!(bad.is_empty(), "not 4xx or 503: {bad:?}");
    let mut server = server;
    assert!(server.alive(), "{}", server.log());
    json(post_png(&client, &server, "/v1/detect", png));
    let peak_mib = server.peak_rss_kib() / 1024;
    eprintln!("{total} hostile requests: all 4xx or 503; peak resident memory {peak_mib} MiB");
    assert!(peak_mib < 2048, "peak resident memory {peak_mib} MiB");
    // One line per refused request.
    let log = server.log();
    assert!(
        log.lines()
            .filter(|l| l.contains("request refused"))
            .count()
            >= 150,
        "{log}"
    );
}

#[test]
fn the_bearer_token_is_required_when_configured() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "  s3cret-token\n").unwrap();
    let server = Server::start(&["--token-file", token.to_str().unwrap()]);
    let client = client();
    let model = server.url("/v1/model");
    let none = client.get(&model).send().unwrap();
    assert_eq!(none.status(), 401);
    assert_eq!(none.headers()["www-authenticate"], "Bearer");
    assert_eq!(
        client
            .get(&model)
            .bearer_auth("s3cret-tokeN")
            .send()
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        client
            .get(&model)
            .bearer_auth("s3cret")
            .send()
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        client
            .get(&model)
            .bearer_auth("s3cret-token")
            .send()
            .unwrap()
            .status(),
        200
    );
    // Probes stay open.
    assert_eq!(
        client.get(server.url("/healthz")).send().unwrap().status(),
        200
    );
    assert_eq!(
        client.get(server.url("/readyz")).send().unwrap().status(),
        200
    );
}

#[test]
fn sigterm_lets_the_requests_in_flight_finish_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let image = std::fs::read(&files[0].0).unwrap();
    // One at a time, so that several wait in the queue when the signal comes.
    let mut server = Server::start(&["--max-batch", "1"]);
    let url = server.url("/v1/detect");
    let threads: Vec<_> = (0..6)
        .map(|_| {
            let (url, bytes) = (url.clone(), image.clone());
            std::thread::spawn(move || {
                match client()
                    .post(url)
                    .header("content-type", "image/png")
                    .body(bytes)
                    .send()
                {
                    // A request still being read when the signal came is refused as the service
                    // drains: 503 shutting_down, with Retry-After.
                    Ok(response) if response.status().as_u16() == 503 => {
                        let body = response.text().unwrap_or_default();
                        assert!(body.contains("shutting_down"), "{body}");
                        Ok(503)
                    }
                    Ok(response) => Ok(response.status().as_u16()),
                    // Sent after the listener closed: refused, which is what shutdown means; or
                    // connected into the kernel's backlog just before it closed and reset there
                    // without a response (seen under load): never let in either.
                    Err(error) if error.is_connect() || error.is_request() => Err(()),
                    Err(error) => panic!("{error}"),
                }
            })
        })
        .collect();
    // Wait until the queue holds at least 3 of them (one more is in the network).
    let metrics_client = client();
    let start = Instant::now();
    let waiting = loop {
        let metrics = metrics_client
            .get(server.url("/metrics"))
            .send()
            .unwrap()
            .text()
            .unwrap();
        let depth = metrics
            .lines()
            .find_map(|l| l.strip_prefix("detr_pose_queue_depth "))
            .and_then(|v| v.trim().parse::<usize>().ok())
            .unwrap_or(0);
        if depth >= 3 {
            break depth;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "{metrics}");
        std::thread::sleep(Duration::from_millis(2));
    };
    server.terminate();
    let outcomes: Vec<Result<u16, ()>> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let answered = outcomes.iter().filter(|o| **o == Ok(200)).count();
    assert!(
        outcomes
            .iter()
            .all(|o| matches!(o, Ok(200) | Ok(503) | Err(()))),
        "{outcomes:?}: {}",
        server.log()
    );
    assert!(
        answered > waiting,
        "{waiting} waited, {answered} answered: {}",
        server.log()
    );
    let status = server.wait(Duration::from_secs(60));
    assert!(status.success(), "exit {status:?}: {}", server.log());
    assert!(server.log().contains("shutting down"));
    // Gone: nothing listens any more.
    assert!(TcpStream::connect(server.address()).is_err());
}

#[test]
fn bad_flags_end_in_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    for (args, expected) in [
        (vec!["serve", "--queue", "0"], "--queue"),
        (vec!["serve", "--max-batch", "100"], "--max-batch"),
        (
            vec!["serve", "--token-file", "missing-token"],
            "missing-token",
        ),
        (
            vec!["serve", "--weights", "missing.safetensors"],
            "missing.safetensors",
        ),
        (vec!["serve", "--threshold", "3"], "--threshold"),
    ] {
        let output = detr_pose(&args, dir.path());
        assert!(!output.status.success(), "{args:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
    }
    // An address already taken.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = taken.local_addr().unwrap().to_string();
    let output = detr_pose(&["serve", "--bind", &address], dir.path());
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains(&address), "{stderr}");
}

#[test]
fn the_python_client_prints_the_pick_list_and_the_poses() {
    let Some(python) = std::env::var_os("DETR_POSE_PYTHON") else {
        eprintln!(
            "DETR_POSE_PYTHON is not set: the Python client is not run (scripts/test.sh sets it)"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let files = generate(dir.path());
    let (image, depth) = &files[0];
    let camera = dir.path().join("data/camera.json");
    let server = Server::start(&[]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/client.py");
    let detect = Command::new(&python)
        .arg(&script)
        .args([server.base.as_str(), image.to_str().unwrap()])
        .output()
        .unwrap();
    assert_success(&detect, "examples/client.py (detect)");
    let expected = json(post_png(
        &client(),
        &server,
        "/v1/detect",
        std::fs::read(image).unwrap(),
    ));
    let stdout = String::from_utf8_lossy(&detect.stdout);
    let count = expected["detections"].as_array().unwrap().len();
    assert_eq!(stdout.lines().count(), count, "{stdout}");
    let first = &expected["detections"][0];
    assert!(
        stdout.lines().next().unwrap().starts_with(&format!(
            "0 {} score {:.2}",
            first["category"].as_str().unwrap(),
            first["score"].as_f64().unwrap()
        )),
        "{stdout}"
    );
    let pose = Command::new(&python)
        .arg(&script)
        .args([
            server.base.as_str(),
            image.to_str().unwrap(),
            depth.to_str().unwrap(),
            camera.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_success(&pose, "examples/client.py (pose)");
    let stdout = String::from_utf8_lossy(&pose.stdout);
    assert_eq!(stdout.lines().count(), count, "{stdout}");
    assert!(stdout.contains(" t=["), "poses in metres: {stdout}");
}
