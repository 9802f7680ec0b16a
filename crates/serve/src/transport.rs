//! Accepting connections and shutting down (issue 13): a connection limit answered with HTTP
//! 503, a deadline on HTTP headers and the websocket handshake (hyper's
//! `header_read_timeout`, which also closes silent TCP connections and idle keep-alive ones),
//! every socket metered against the request budget ([`crate::limits`]), and a bounded drain:
//! the first SIGINT / SIGTERM stops accepting and lets each request being answered finish,
//! the grace period bounds the wait, a second signal ends it at once.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

use crate::inference::InferenceThread;
use crate::limits::{BufferBudget, ConnMeter, MeteredStream};
use crate::msgpack::encode;
use crate::server::{Runner, ServeOptions};
use crate::session::{app, AppState};

/// How [`serve`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shutdown {
    /// Every connection finished within the grace period.
    Drained,
    /// The grace period ran out with this many connections still open; they were cut.
    GraceExpired { cut: usize },
    /// A second signal arrived during the drain.
    Forced { cut: usize },
}

/// Serves until the first shutdown signal (`signals` counts them), then drains: see the
/// module doc.
pub async fn serve(
    runner: Runner,
    options: ServeOptions,
    listener: TcpListener,
    mut signals: watch::Receiver<u32>,
) -> anyhow::Result<Shutdown> {
    options.validate()?;
    let addr = listener.local_addr()?;
    tracing::info!(event = "listening", %addr, limits = %options.summary());
    if !addr.ip().is_loopback() && options.api_key.is_none() {
        tracing::warn!(
            "listening on {addr} without an API key: anyone who can reach this address can drive \
             the robot (set --api-key or STRATA_API_KEY)"
        );
    }
    let metadata = encode(&runner.metadata())?;
    let inference = InferenceThread::spawn(runner, options.max_queued_requests)?;
    let (drain_tx, draining) = watch::channel(false);
    let budget = BufferBudget::new(options.max_buffered_bytes);
    let slots = Arc::new(Semaphore::new(options.max_connections));
    let state = Arc::new(AppState {
        inference,
        metadata,
        options: options.clone(),
        metrics: Mutex::default(),
        budget: budget.clone(),
        slots: slots.clone(),
        draining: draining.clone(),
    });
    let router = app(state.clone());

    loop {
        let (stream, _peer) = tokio::select! {
            _ = until(&mut signals, |n| *n >= 1) => break,
            accepted = listener.accept() => match accepted {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors, typically: keep serving the open connections.
                    tracing::warn!(event = "accept failed", error = %e);
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let _ = stream.set_nodelay(true);
        match slots.clone().try_acquire_owned() {
            Ok(permit) => {
                let meter = ConnMeter::new(budget.clone(), Some(permit));
                tokio::spawn(http_connection(
                    stream,
                    meter,
                    router.clone(),
                    options.header_timeout,
                    draining.clone(),
                ));
            }
            Err(_) => {
                state
                    .metrics
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .refused_connections += 1;
                tokio::spawn(refuse_busy(stream, options.max_connections));
            }
        }
    }

    drop(listener);
    let open = |s: &Semaphore| options.max_connections - s.available_permits();
    tracing::info!(
        event = "shutting down",
        open_connections = open(&slots),
        grace_s = options.shutdown_grace.as_secs_f64(),
        "finishing the requests being answered; a second signal exits at once"
    );
    let _ = drain_tx.send(true);
    let all_closed = slots.acquire_many(options.max_connections as u32);
    let outcome = tokio::select! {
        _ = all_closed => Shutdown::Drained,
        _ = tokio::time::sleep(options.shutdown_grace) => Shutdown::GraceExpired { cut: open(&slots) },
        _ = until(&mut signals, |n| *n >= 2) => Shutdown::Forced { cut: open(&slots) },
    };
    match outcome {
        Shutdown::Drained => tracing::info!(event = "drained"),
        Shutdown::GraceExpired { cut } => tracing::warn!(
            event = "grace period over",
            cut,
            "{cut} connections still open after --shutdown-grace-s; closing them"
        ),
        Shutdown::Forced { cut } => {
            tracing::warn!(event = "second signal", cut, "exiting without draining")
        }
    }
    Ok(outcome)
}

/// One TCP connection: HTTP/1 with the header deadline, upgraded to a websocket on `/`.
async fn http_connection(
    stream: TcpStream,
    meter: Arc<ConnMeter>,
    router: axum::Router,
    header_timeout: Duration,
    mut draining: watch::Receiver<bool>,
) {
    let io = TokioIo::new(MeteredStream::new(stream, meter.clone()));
    let service = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
        // The head has been read: its bytes go back to the budget (requests here have no body).
        meter.release();
        req.extensions_mut().insert(meter.clone());
        let router = router.clone();
        async move { router.oneshot(req).await }
    });
    let mut builder = http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(header_timeout);
    let conn = builder.serve_connection(io, service).with_upgrades();
    tokio::pin!(conn);
    tokio::select! {
        r = conn.as_mut() => {
            if let Err(e) = r {
                tracing::debug!(event = "http connection ended", error = %e);
            }
        }
        _ = until(&mut draining, |d| *d) => {
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        }
    }
}

/// Answers 503 without reading the request, then closes.
async fn refuse_busy(mut stream: TcpStream, max: usize) {
    let body = format!("server busy: {max} connections open (--max-connections)\n");
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\n\
         content-length: {}\r\nconnection: close\r\nretry-after: 1\r\n\r\n{body}",
        body.len()
    );
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        stream.shutdown().await?;
        // Read what the client sent so closing does not reset the connection before it has
        // read the answer.
        let mut sink = [0u8; 4096];
        while stream.read(&mut sink).await? > 0 {}
        Ok::<_, std::io::Error>(())
    };
    let _ = tokio::time::timeout(Duration::from_secs(1), write).await;
}

/// Resolves once `rx` holds a value `done` accepts (never, when its sender is gone). Holds no
/// borrow of the value, so the future stays `Send`.
pub(crate) async fn until<T>(rx: &mut watch::Receiver<T>, done: impl FnMut(&T) -> bool) {
    if rx.wait_for(done).await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Counts SIGINT / SIGTERM (the receiver [`serve`] takes). Call inside the runtime.
pub fn shutdown_signals() -> watch::Receiver<u32> {
    let (tx, rx) = watch::channel(0u32);
    tokio::spawn(async move {
        #[cfg(unix)]
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        loop {
            #[cfg(unix)]
            let term_recv = async {
                match term.as_mut() {
                    Some(s) => {
                        s.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            #[cfg(not(unix))]
            let term_recv = std::future::pending::<()>();
            tokio::select! {
                r = tokio::signal::ctrl_c() => if r.is_err() { std::future::pending::<()>().await },
                _ = term_recv => {}
            }
            tx.send_modify(|n| *n += 1);
        }
    });
    rx
}
