//! A `strata serve` process on a fresh tiny checkpoint, for the tests that talk to it
//! (included with `#[path]`).

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use strata_serve::msgpack::{NdArray, Value};

pub struct Server {
    pub child: Child,
    pub port: u16,
    _dir: Option<tempfile::TempDir>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn start(extra: &[&str]) -> Server {
    start_with(&[], extra)
}

pub fn start_with(init: &[&str], extra: &[&str]) -> Server {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), init);
    let mut server = serve_checkpoint(&ckpt, extra, &[]);
    server._dir = Some(dir);
    server
}

/// `strata checkpoint init --preset tiny INIT... DIR/tiny`.
pub fn init_checkpoint(dir: &Path, init: &[&str]) -> PathBuf {
    let ckpt = dir.join("tiny");
    let st = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["checkpoint", "init", "--preset", "tiny"])
        .args(init)
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    ckpt
}

/// `strata serve --checkpoint CKPT EXTRA...` on a free port, with `env` set, once it listens.
pub fn serve_checkpoint(ckpt: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--checkpoint"])
        .arg(ckpt)
        .args(["--port", &port.to_string()])
        .args(extra)
        .envs(env.iter().copied())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("server exited with {status} before listening");
        }
        assert!(Instant::now() < deadline, "server did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    Server {
        child,
        port,
        _dir: None,
    }
}

/// A LIBERO observation as openpi's example sends it: two uniform 224² frames, an 8-dim state.
pub fn obs(gray: u8, state: f64) -> Value {
    let img =
        |v: u8| Value::NdArray(NdArray::from_u8(&[224, 224, 3], &vec![v; 224 * 224 * 3]).unwrap());
    Value::map([
        ("observation/image", img(gray)),
        ("observation/wrist_image", img(gray / 2 + 40)),
        (
            "observation/state",
            Value::NdArray(NdArray::from_slice(&[8], &[state; 8]).unwrap()),
        ),
        ("prompt", Value::String("pick up the black bowl".into())),
    ])
}
