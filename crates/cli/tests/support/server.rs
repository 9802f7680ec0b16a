//! A `strata serve` process on a fresh tiny checkpoint, for the tests that talk to it
//! (included with `#[path]`).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Server {
    pub child: Child,
    pub port: u16,
    _dir: tempfile::TempDir,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[allow(dead_code)]
pub fn start(extra: &[&str]) -> Server {
    start_with(&[], extra)
}

pub fn start_with(init: &[&str], extra: &[&str]) -> Server {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny");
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
    let port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--checkpoint"])
        .arg(&ckpt)
        .args(["--port", &port.to_string()])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "server did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    Server {
        child,
        port,
        _dir: dir,
    }
}
