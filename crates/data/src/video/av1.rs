//! A safe wrapper over rav1d (the Rust port of dav1d) through its dav1d C API
//! (`rav1d::src::lib::dav1d_*`, the same calls FFmpeg's `libavcodec/libdav1d.c` makes).
//!
//! One [`Decoder`] decodes one stream on the calling thread (`n_threads = 1`,
//! `max_frame_delay = 1`), so each temporal unit sent gives its picture at once, as FFmpeg's
//! default single-threaded decoding does; dataset loaders parallelise across files instead.

use std::collections::VecDeque;
use std::ffi::c_int;
use std::mem::MaybeUninit;
use std::ptr::NonNull;

use rav1d::include::dav1d::data::Dav1dData;
use rav1d::include::dav1d::dav1d::{Dav1dContext, Dav1dSettings};
use rav1d::include::dav1d::headers::{
    DAV1D_MC_BT2020_CL, DAV1D_MC_BT2020_NCL, DAV1D_MC_BT470BG, DAV1D_MC_BT601, DAV1D_MC_BT709,
    DAV1D_MC_FCC, DAV1D_MC_SMPTE240, DAV1D_PIXEL_LAYOUT_I420,
};
use rav1d::include::dav1d::picture::Dav1dPicture;
use rav1d::src::lib as dav1d;

use super::yuv::Matrix;

/// A dav1d error code as text (dav1d returns negative errno values).
fn describe(code: c_int) -> String {
    format!("rav1d: {}", std::io::Error::from_raw_os_error(-code))
}

fn is_again(code: c_int) -> bool {
    std::io::Error::from_raw_os_error(-code).kind() == std::io::ErrorKind::WouldBlock
}

pub(crate) struct Decoder {
    ctx: Option<Dav1dContext>,
    /// Pictures taken out while a send was refused (`EAGAIN`), handed out first.
    ready: VecDeque<Picture>,
}

impl Decoder {
    pub fn new() -> Result<Self, String> {
        let mut s = MaybeUninit::<Dav1dSettings>::uninit();
        // SAFETY: `dav1d_default_settings` writes a complete `Dav1dSettings` to the pointer it
        // is given (it may be uninitialized), after which `s` is initialized.
        let mut s = unsafe {
            dav1d::dav1d_default_settings(NonNull::new_unchecked(s.as_mut_ptr()));
            s.assume_init()
        };
        s.n_threads = 1;
        s.max_frame_delay = 1;
        // SAFETY: the logger is two `Option`s of non-null pointers (cookie, callback), for which
        // all-zero bytes are `None, None`: dav1d's "no logger". Errors still come back as return
        // codes; only dav1d's own stderr messages are silenced.
        unsafe {
            std::ptr::write_bytes(
                std::ptr::addr_of_mut!(s.logger).cast::<u8>(),
                0,
                std::mem::size_of_val(&s.logger),
            );
        }
        let mut ctx: Option<Dav1dContext> = None;
        // SAFETY: `ctx` is valid to write to and `s` valid to read from for the call.
        let r = unsafe {
            dav1d::dav1d_open(Some(NonNull::from(&mut ctx)), Some(NonNull::from(&mut s)))
        };
        if r.0 < 0 || ctx.is_none() {
            return Err(describe(r.0));
        }
        Ok(Decoder {
            ctx,
            ready: VecDeque::new(),
        })
    }

    /// Sends one temporal unit of `size` bytes, written into dav1d's own buffer by `fill` (so
    /// the sample is read from disk straight into it). `timestamp` comes back on the picture it
    /// produces ([`Picture::timestamp`]).
    pub fn send(
        &mut self,
        size: usize,
        timestamp: i64,
        fill: impl FnOnce(&mut [u8]) -> Result<(), String>,
    ) -> Result<(), String> {
        if size == 0 {
            return Ok(());
        }
        let mut data = Dav1dData::default();
        // SAFETY: `data` is valid to write to; on success it owns a fresh buffer of `size` bytes.
        let ptr = unsafe { dav1d::dav1d_data_create(Some(NonNull::from(&mut data)), size) };
        if ptr.is_null() {
            return Err(format!("rav1d: cannot allocate {size} bytes"));
        }
        // SAFETY: `ptr` points to the `size` writable bytes `dav1d_data_create` just allocated,
        // owned by `data`, which is neither read nor freed while the slice lives.
        let buf = unsafe { std::slice::from_raw_parts_mut(ptr, size) };
        if let Err(e) = fill(buf) {
            // SAFETY: `data` came from `dav1d_data_create` and was not sent.
            unsafe { dav1d::dav1d_data_unref(Some(NonNull::from(&mut data))) };
            return Err(e);
        }
        data.m.timestamp = timestamp;
        while data.sz > 0 {
            // SAFETY: `ctx` is open; `data` is a valid dav1d data reference that dav1d reads and
            // updates (it consumes it, leaving `sz == 0`, or leaves it for a later retry).
            let r = unsafe { dav1d::dav1d_send_data(self.ctx, Some(NonNull::from(&mut data))) };
            if r.0 >= 0 {
                continue;
            }
            if !is_again(r.0) {
                // SAFETY: `data` is still ours after a failed send.
                unsafe { dav1d::dav1d_data_unref(Some(NonNull::from(&mut data))) };
                return Err(describe(r.0));
            }
            // The decoder is full: take a picture out, then retry.
            match self.get_picture() {
                Ok(Some(p)) => self.ready.push_back(p),
                Ok(None) => {}
                Err(e) => {
                    // SAFETY: as above.
                    unsafe { dav1d::dav1d_data_unref(Some(NonNull::from(&mut data))) };
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    /// The next decoded picture, if one is ready.
    pub fn picture(&mut self) -> Result<Option<Picture>, String> {
        if let Some(p) = self.ready.pop_front() {
            return Ok(Some(p));
        }
        self.get_picture()
    }

    fn get_picture(&mut self) -> Result<Option<Picture>, String> {
        let mut p = Box::<Dav1dPicture>::default();
        // SAFETY: `ctx` is open and `p` valid to write to; on success `p` holds a reference
        // that `Picture`'s `Drop` gives back with `dav1d_picture_unref`.
        let r = unsafe { dav1d::dav1d_get_picture(self.ctx, Some(NonNull::from(&mut *p))) };
        if r.0 >= 0 {
            return Ok(Some(Picture(p)));
        }
        if is_again(r.0) {
            return Ok(None);
        }
        Err(describe(r.0))
    }
}

impl Drop for Decoder {
    fn drop(&mut self) {
        self.ready.clear();
        // SAFETY: `ctx` came from `dav1d_open` and is closed once; `dav1d_close` sets it to None.
        unsafe { dav1d::dav1d_close(Some(NonNull::from(&mut self.ctx))) };
    }
}

/// A decoded picture (a reference into the decoder's pool, released on drop).
pub(crate) struct Picture(Box<Dav1dPicture>);

impl Drop for Picture {
    fn drop(&mut self) {
        // SAFETY: the picture holds a reference from `dav1d_get_picture`, released once here.
        unsafe { dav1d::dav1d_picture_unref(Some(NonNull::from(&mut *self.0))) };
    }
}

impl Picture {
    pub fn width(&self) -> usize {
        self.0.p.w as usize
    }
    pub fn height(&self) -> usize {
        self.0.p.h as usize
    }
    pub fn timestamp(&self) -> i64 {
        self.0.m.timestamp
    }

    /// 8-bit 4:2:0, the layout [`Self::planes_420`] reads.
    pub fn is_8bit_420(&self) -> bool {
        self.0.p.bpc == 8 && self.0.p.layout == DAV1D_PIXEL_LAYOUT_I420
    }

    /// What the picture's layout is, for error messages.
    pub fn describe_layout(&self) -> String {
        let layout = match self.0.p.layout {
            0 => "4:0:0",
            1 => "4:2:0",
            2 => "4:2:2",
            _ => "4:4:4",
        };
        format!("{layout} {}-bit", self.0.p.bpc)
    }

    /// The YUV→RGB matrix for the sequence header's `matrix_coefficients`, as swscale's
    /// `sws_getCoefficients` picks it (unspecified and unknown values: BT.601).
    pub fn matrix(&self) -> Matrix {
        let mtrx = self.seq_header().map(|h| h.mtrx);
        match mtrx {
            Some(DAV1D_MC_BT709) => Matrix::BT709,
            Some(DAV1D_MC_FCC) => Matrix::FCC,
            Some(DAV1D_MC_BT470BG | DAV1D_MC_BT601) => Matrix::BT601,
            Some(DAV1D_MC_SMPTE240) => Matrix::SMPTE240M,
            Some(DAV1D_MC_BT2020_NCL | DAV1D_MC_BT2020_CL) => Matrix::BT2020,
            _ => Matrix::BT601,
        }
    }

    fn seq_header(&self) -> Option<&rav1d::include::dav1d::headers::Dav1dSequenceHeader> {
        // SAFETY: a picture from `dav1d_get_picture` points to its sequence header, kept alive by
        // the picture's reference (`seq_hdr_ref`) until `dav1d_picture_unref`.
        self.0.seq_hdr.map(|h| unsafe { h.as_ref() })
    }

    /// The Y, U, V planes with their strides (Y stride, chroma stride) of an 8-bit 4:2:0
    /// picture ([`Self::is_8bit_420`] must hold).
    pub fn planes_420(&self) -> ([&[u8]; 3], [usize; 2]) {
        assert!(
            self.is_8bit_420(),
            "planes_420 on a {}",
            self.describe_layout()
        );
        let (w, h) = (self.width(), self.height());
        let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
        let stride = [self.0.stride[0] as usize, self.0.stride[1] as usize];
        let plane = |i: usize, rows: usize, cols: usize, stride: usize| -> &[u8] {
            let len = if rows == 0 {
                0
            } else {
                (rows - 1) * stride + cols
            };
            match self.0.data[i] {
                // SAFETY: dav1d allocates each plane with `rows` rows of `stride` bytes (the
                // last row at least `cols` long); the memory lives until the picture is unref'd,
                // which cannot happen while `self` is borrowed.
                Some(p) => unsafe { std::slice::from_raw_parts(p.as_ptr().cast::<u8>(), len) },
                None => &[],
            }
        };
        (
            [
                plane(0, h, w, stride[0]),
                plane(1, ch, cw, stride[1]),
                plane(2, ch, cw, stride[1]),
            ],
            stride,
        )
    }
}
