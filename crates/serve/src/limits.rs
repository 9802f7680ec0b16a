//! Bounded memory per server: every byte a client sends is charged to one server-wide budget
//! from the moment it is read until its request has been answered, so stalled, unfinished or
//! concurrent maximum-size requests cannot hold more than `--max-buffered-mb` between them
//! (issue 13: 20 stalled frames held 600 MiB, 16 concurrent maximum-size requests ~1 GB).
//!
//! [`MeteredStream`] wraps each accepted TCP stream (and so, after the upgrade, the websocket):
//! a read may take only what the budget has left, and waits (TCP back-pressure on the client)
//! when it is spent. [`ConnMeter`] is the connection's account: what it holds, when it last
//! read, and since when a request has been arriving; its connection-limit permit lives in it,
//! so a connection counts against `--max-connections` until its socket is dropped.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::sync::OwnedSemaphorePermit;

/// Bytes read from clients and not yet answered, server-wide.
#[derive(Debug)]
pub struct BufferBudget {
    limit: usize,
    held: AtomicUsize,
}

impl BufferBudget {
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Self {
            limit,
            held: AtomicUsize::new(0),
        })
    }

    /// Reserves up to `want` bytes; returns how many (0 when the budget is spent).
    fn reserve(&self, want: usize) -> usize {
        let mut held = self.held.load(Ordering::Relaxed);
        loop {
            let n = want.min(self.limit.saturating_sub(held));
            if n == 0 {
                return 0;
            }
            match self.held.compare_exchange_weak(
                held,
                held + n,
                Ordering::AcqRel,
                Ordering::Relaxed,
            ) {
                Ok(_) => return n,
                Err(now) => held = now,
            }
        }
    }

    fn release(&self, n: usize) {
        self.held.fetch_sub(n, Ordering::AcqRel);
    }

    /// Bytes held now.
    pub fn held(&self) -> usize {
        self.held.load(Ordering::Relaxed)
    }

    pub fn limit(&self) -> usize {
        self.limit
    }
}

/// One connection's account (shared by its stream and its handler).
#[derive(Debug)]
pub struct ConnMeter {
    budget: Arc<BufferBudget>,
    /// Bytes read since the last [`Self::release`].
    held: AtomicUsize,
    /// Milliseconds since `epoch` of the last read that returned data.
    last_read_ms: AtomicU64,
    /// Milliseconds since `epoch` (+1) of the first byte read after the last release; 0 = none.
    arriving_since_ms: AtomicU64,
    epoch: Instant,
    /// Returned to the connection limit when the last handle drops.
    _permit: Option<OwnedSemaphorePermit>,
}

impl ConnMeter {
    pub fn new(budget: Arc<BufferBudget>, permit: Option<OwnedSemaphorePermit>) -> Arc<Self> {
        Arc::new(Self {
            budget,
            held: AtomicUsize::new(0),
            last_read_ms: AtomicU64::new(0),
            arriving_since_ms: AtomicU64::new(0),
            epoch: Instant::now(),
            _permit: permit,
        })
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    fn charge(&self, n: usize) {
        let now = self.now_ms();
        self.held.fetch_add(n, Ordering::AcqRel);
        self.last_read_ms.store(now, Ordering::Relaxed);
        let _ = self.arriving_since_ms.compare_exchange(
            0,
            now + 1,
            Ordering::AcqRel,
            Ordering::Relaxed,
        );
    }

    /// The request read so far has been answered (or was a control frame): its bytes go back
    /// to the budget.
    pub fn release(&self) {
        let n = self.held.swap(0, Ordering::AcqRel);
        self.budget.release(n);
        self.arriving_since_ms.store(0, Ordering::Relaxed);
    }

    /// How long the peer has sent nothing.
    pub fn silent_for(&self) -> Duration {
        let last = self.last_read_ms.load(Ordering::Relaxed);
        Duration::from_millis(self.now_ms().saturating_sub(last))
    }

    /// How long the request now arriving has been arriving (None when nothing is pending).
    pub fn arriving_for(&self) -> Option<Duration> {
        match self.arriving_since_ms.load(Ordering::Relaxed) {
            0 => None,
            t => Some(Duration::from_millis(self.now_ms().saturating_sub(t - 1))),
        }
    }
}

impl Drop for ConnMeter {
    fn drop(&mut self) {
        self.budget.release(*self.held.get_mut());
    }
}

/// How often a read blocked on the budget looks again.
const BUDGET_RETRY: Duration = Duration::from_millis(5);

/// A stream whose reads are charged to its connection's [`ConnMeter`].
pub struct MeteredStream<S> {
    inner: S,
    meter: Arc<ConnMeter>,
    retry: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl<S> MeteredStream<S> {
    pub fn new(inner: S, meter: Arc<ConnMeter>) -> Self {
        Self {
            inner,
            meter,
            retry: None,
        }
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for MeteredStream<S> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        if buf.remaining() == 0 {
            return Poll::Ready(Ok(()));
        }
        let granted = this.meter.budget.reserve(buf.remaining());
        if granted == 0 {
            // Spent: wait until other requests are answered. The client's TCP window fills and
            // it blocks; its own timeouts (request, idle) still run in the handler.
            let sleep = this
                .retry
                .get_or_insert_with(|| Box::pin(tokio::time::sleep(BUDGET_RETRY)));
            if sleep.as_mut().poll(cx).is_ready() {
                sleep
                    .as_mut()
                    .reset(tokio::time::Instant::now() + BUDGET_RETRY);
                let _ = sleep.as_mut().poll(cx);
            }
            return Poll::Pending;
        }
        let mut limited = buf.take(granted);
        let res = Pin::new(&mut this.inner).poll_read(cx, &mut limited);
        let n = limited.filled().len();
        this.meter.budget.release(granted - n);
        if n > 0 {
            // SAFETY: `limited` borrows `buf`'s unfilled part; its first `n` bytes were written.
            unsafe { buf.assume_init(n) };
            buf.advance(n);
            this.meter.charge(n);
        }
        res
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for MeteredStream<S> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[test]
    fn the_budget_is_never_exceeded_and_comes_back() {
        let b = BufferBudget::new(100);
        assert_eq!(b.reserve(60), 60);
        assert_eq!(b.reserve(60), 40);
        assert_eq!(b.reserve(1), 0);
        b.release(100);
        assert_eq!(b.held(), 0);
    }

    #[tokio::test]
    async fn reads_wait_for_the_budget_and_release_returns_it() {
        let budget = BufferBudget::new(10);
        let (mut client, server) = tokio::io::duplex(64);
        let meter = ConnMeter::new(budget.clone(), None);
        let mut s = MeteredStream::new(server, meter.clone());
        client.write_all(&[7u8; 25]).await.unwrap();
        let mut got = vec![0u8; 64];
        let n = s.read(&mut got).await.unwrap();
        assert_eq!(n, 10, "a read takes no more than the budget has left");
        assert_eq!(budget.held(), 10);
        assert!(meter.arriving_for().is_some());
        // Spent: the next read waits until the request is answered.
        let blocked = tokio::time::timeout(Duration::from_millis(50), s.read(&mut got[10..])).await;
        assert!(blocked.is_err(), "read went past the budget");
        meter.release();
        assert_eq!(budget.held(), 0);
        assert!(meter.arriving_for().is_none());
        let n = s.read(&mut got[10..]).await.unwrap();
        assert_eq!(n, 10);
        drop(s);
        drop(meter);
        assert_eq!(
            budget.held(),
            0,
            "a dropped connection returns what it held"
        );
    }
}
