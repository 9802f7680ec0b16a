//! A small ISO-BMFF (mp4) reader: the first video track's sample table and sample entry, enough to
//! feed a decoder sample by sample and to probe a file without FFmpeg.
//!
//! Why our own and not `re_mp4` / `mp4`: a truncated or corrupt LeRobot video must be an error
//! naming the file, never a panic (re_mp4 0.5 indexes `stco` / `stsc` unchecked); only the `moov`
//! box is read into memory, not the whole (often hundreds of MB) file; the `mp4` crate has no
//! `av01` sample entry. Box layouts follow ISO/IEC 14496-12 and the AV1-ISOBMFF binding; sample
//! times follow FFmpeg's mov demuxer (`libavformat/mov.c`): `pts = dts + ctts`, shifted by the
//! first edit of the edit list, so they are the timestamps pyav / torchcodec report.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

/// Why a file could not be read as an mp4; the caller adds the path.
#[derive(Debug)]
pub(crate) enum Mp4Error {
    /// No ISO-BMFF structure at all (another container, or garbage).
    NotMp4(String),
    /// An mp4 that is truncated or inconsistent.
    Corrupt(String),
    Io(std::io::Error),
}

impl std::fmt::Display for Mp4Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Mp4Error::NotMp4(m) => write!(f, "not an mp4 (ISO-BMFF) file: {m}"),
            Mp4Error::Corrupt(m) => write!(f, "corrupt or truncated mp4: {m}"),
            Mp4Error::Io(e) => write!(f, "cannot read: {e}"),
        }
    }
}

type Result<T> = std::result::Result<T, Mp4Error>;

fn corrupt(m: impl Into<String>) -> Mp4Error {
    Mp4Error::Corrupt(m.into())
}

/// One coded sample (for AV1: one temporal unit) in decode order.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sample {
    pub offset: u64,
    pub size: u32,
    /// Presentation time in track timescale units.
    pub pts: i64,
    /// A sync sample (key frame): decoding can start here.
    pub sync: bool,
}

/// The AV1 codec configuration record (`av1C`), AV1-ISOBMFF §2.3.
#[derive(Debug, Clone)]
pub(crate) struct Av1Config {
    pub high_bitdepth: bool,
    pub twelve_bit: bool,
    pub monochrome: bool,
    pub subsampling_x: bool,
    pub subsampling_y: bool,
    /// The sequence header (and any metadata) OBUs, sent to the decoder before the first sample.
    pub config_obus: Vec<u8>,
}

impl Av1Config {
    /// FFmpeg's name for the decoded pixel format (`libavcodec/libdav1d.c`'s table).
    pub fn pix_fmt(&self) -> String {
        let depth = match (self.high_bitdepth, self.twelve_bit) {
            (false, _) => "",
            (true, false) => "10le",
            (true, true) => "12le",
        };
        let base = if self.monochrome {
            "gray"
        } else {
            match (self.subsampling_x, self.subsampling_y) {
                (true, true) => "yuv420p",
                (true, false) => "yuv422p",
                _ => "yuv444p",
            }
        };
        format!("{base}{depth}")
    }

    /// 8-bit 4:2:0, the only layout the native path converts (LeRobot writes yuv420p).
    pub fn is_8bit_420(&self) -> bool {
        !self.high_bitdepth && !self.monochrome && self.subsampling_x && self.subsampling_y
    }
}

/// The first video track of an mp4, as its sample entry and sample table describe it.
#[derive(Debug)]
pub(crate) struct Track {
    /// Canonical codec name as FFmpeg / pyav spell it (`av1`, `h264`, `hevc`, ...), else the
    /// sample entry's fourcc.
    pub codec: String,
    pub width: usize,
    pub height: usize,
    pub timescale: u32,
    /// Track duration in timescale units (`mdhd`), 0 when unknown.
    pub duration: u64,
    /// Pixel format when the sample entry tells it (`av1C`, `avcC`, `hvcC`), else empty.
    pub pix_fmt: String,
    pub av1: Option<Av1Config>,
    /// Decode order.
    pub samples: Vec<Sample>,
    /// Sum of the sample durations (`stts`).
    stts_total: u64,
    /// The sample duration when all are equal (the last may differ).
    stts_constant: Option<u32>,
}

/// An open mp4: its video track and the file its samples are read from.
pub(crate) struct Movie {
    pub track: Track,
    file: File,
    file_len: u64,
}

impl Movie {
    /// Parses the file's `moov` box (the sample data stays on disk).
    pub fn open(path: &Path) -> Result<Movie> {
        let mut file = File::open(path).map_err(Mp4Error::Io)?;
        let file_len = file.metadata().map_err(Mp4Error::Io)?.len();
        let moov = read_moov(&mut file, file_len)?;
        Ok(Movie {
            track: parse_moov(&moov)?,
            file,
            file_len,
        })
    }

    /// Reads sample `i` into `buf` (exactly its size).
    pub fn read_sample(&mut self, i: usize, buf: &mut [u8]) -> Result<()> {
        let s = self.track.samples[i];
        let end = s.offset + s.size as u64;
        if end > self.file_len {
            return Err(corrupt(format!(
                "sample {i} (bytes {}..{end}) lies past the end of the file ({} bytes): truncated",
                s.offset, self.file_len
            )));
        }
        self.file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(buf))
            .map_err(Mp4Error::Io)
    }
}

impl Track {
    /// Average frame rate as FFmpeg's mov demuxer sets `avg_frame_rate`: one sample duration when
    /// they are constant (the last may differ), else samples / total duration.
    pub fn fps(&self) -> f64 {
        let n = self.samples.len() as f64;
        match self.stts_constant {
            Some(d) if d > 0 => self.timescale as f64 / d as f64,
            _ if self.stts_total > 0 => n * self.timescale as f64 / self.stts_total as f64,
            _ => 0.0,
        }
    }

    pub fn duration_s(&self) -> f64 {
        let d = if self.duration > 0 {
            self.duration
        } else {
            self.stts_total
        };
        d as f64 / self.timescale as f64
    }
}

/// Big-endian cursor over a box payload; every read is bounds-checked.
struct Cur<'a> {
    b: &'a [u8],
    what: &'static str,
}

impl<'a> Cur<'a> {
    fn new(b: &'a [u8], what: &'static str) -> Self {
        Cur { b, what }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.b.len() < n {
            return Err(corrupt(format!("box {} is cut short", self.what)));
        }
        let (h, t) = self.b.split_at(n);
        self.b = t;
        Ok(h)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_be_bytes(self.take(2)?.try_into().expect("2")))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_be_bytes(self.take(4)?.try_into().expect("4")))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_be_bytes(self.take(8)?.try_into().expect("8")))
    }
    /// A full box's version (flags skipped).
    fn version(&mut self) -> Result<u8> {
        let v = self.u8()?;
        self.take(3)?;
        Ok(v)
    }
    /// `count` entries of `size` bytes each must fit what is left.
    fn check_entries(&self, count: u32, size: usize) -> Result<usize> {
        let n = count as usize;
        if n.checked_mul(size).is_none_or(|b| b > self.b.len()) {
            return Err(corrupt(format!(
                "box {} declares {count} entries, more than it holds",
                self.what
            )));
        }
        Ok(n)
    }
}

/// Children of a container box payload as (fourcc, payload).
fn children(b: &[u8]) -> Result<Vec<([u8; 4], &[u8])>> {
    let mut out = Vec::new();
    let mut rest = b;
    while rest.len() >= 8 {
        let size32 = u32::from_be_bytes(rest[0..4].try_into().expect("4")) as u64;
        let kind: [u8; 4] = rest[4..8].try_into().expect("4");
        let (hdr, size) = match size32 {
            1 if rest.len() >= 16 => (16, u64::from_be_bytes(rest[8..16].try_into().expect("8"))),
            0 => (8, rest.len() as u64),
            s => (8, s),
        };
        if size < hdr || size > rest.len() as u64 {
            return Err(corrupt(format!(
                "box {:?} of {size} bytes overruns its parent",
                String::from_utf8_lossy(&kind)
            )));
        }
        out.push((kind, &rest[hdr as usize..size as usize]));
        rest = &rest[size as usize..];
    }
    Ok(out)
}

fn child<'a>(kids: &[([u8; 4], &'a [u8])], kind: &[u8; 4]) -> Option<&'a [u8]> {
    kids.iter().find(|(k, _)| k == kind).map(|(_, b)| *b)
}

fn need<'a>(kids: &[([u8; 4], &'a [u8])], kind: &[u8; 4], parent: &str) -> Result<&'a [u8]> {
    child(kids, kind).ok_or_else(|| {
        corrupt(format!(
            "{parent} has no {} box",
            String::from_utf8_lossy(kind)
        ))
    })
}

/// Walks the top-level boxes and returns the `moov` payload.
fn read_moov(file: &mut File, file_len: u64) -> Result<Vec<u8>> {
    let mut pos = 0u64;
    let mut seen = Vec::new();
    while pos + 8 <= file_len {
        file.seek(SeekFrom::Start(pos)).map_err(Mp4Error::Io)?;
        let mut h = [0u8; 16];
        let got = file
            .read(&mut h)
            .and_then(|n| {
                if n < 8 {
                    Err(std::io::ErrorKind::UnexpectedEof.into())
                } else {
                    Ok(n)
                }
            })
            .map_err(Mp4Error::Io)?;
        let size32 = u32::from_be_bytes(h[0..4].try_into().expect("4")) as u64;
        let kind: [u8; 4] = h[4..8].try_into().expect("4");
        if seen.is_empty() && !matches!(&kind, b"ftyp" | b"moov" | b"mdat" | b"free" | b"wide") {
            return Err(Mp4Error::NotMp4(format!(
                "it starts with {:02x?}, not an ftyp box",
                &h[..8]
            )));
        }
        let (hdr, size) = match size32 {
            1 if got >= 16 => (16, u64::from_be_bytes(h[8..16].try_into().expect("8"))),
            0 => (8, file_len - pos),
            s => (8, s),
        };
        if size < hdr {
            return Err(corrupt(format!("box at byte {pos} has a bad size {size}")));
        }
        seen.push(String::from_utf8_lossy(&kind).into_owned());
        if &kind == b"moov" {
            if pos + size > file_len {
                return Err(corrupt(format!(
                    "the moov box (bytes {pos}..{}) runs past the end of the file ({file_len} bytes)",
                    pos + size
                )));
            }
            let mut moov = vec![0u8; (size - hdr) as usize];
            file.seek(SeekFrom::Start(pos + hdr))
                .map_err(Mp4Error::Io)?;
            file.read_exact(&mut moov).map_err(Mp4Error::Io)?;
            return Ok(moov);
        }
        pos += size;
    }
    if seen.is_empty() {
        return Err(Mp4Error::NotMp4(format!("only {file_len} bytes")));
    }
    Err(corrupt(format!(
        "no moov box (top-level boxes: {}); the file is truncated or was never finished",
        seen.join(", ")
    )))
}

fn parse_moov(moov: &[u8]) -> Result<Track> {
    let kids = children(moov)?;
    let mvhd = need(&kids, b"mvhd", "moov")?;
    let movie_timescale = {
        let mut c = Cur::new(mvhd, "mvhd");
        let v = c.version()?;
        c.take(if v == 1 { 16 } else { 8 })?;
        c.u32()?
    };
    let fragmented = child(&kids, b"mvex").is_some();
    for (kind, trak) in &kids {
        if kind != b"trak" {
            continue;
        }
        let tk = children(trak)?;
        let mdia = children(need(&tk, b"mdia", "trak")?)?;
        let hdlr = need(&mdia, b"hdlr", "mdia")?;
        if hdlr.get(8..12) != Some(b"vide") {
            continue;
        }
        let track = parse_video_trak(&tk, &mdia, movie_timescale)?;
        if track.samples.is_empty() && fragmented {
            return Err(corrupt(
                "fragmented mp4 (samples in moof boxes) is not supported by the built-in reader",
            ));
        }
        if track.samples.is_empty() {
            return Err(corrupt("the video track has no samples"));
        }
        return Ok(track);
    }
    Err(corrupt("no video track"))
}

fn parse_video_trak(
    tk: &[([u8; 4], &[u8])],
    mdia: &[([u8; 4], &[u8])],
    movie_timescale: u32,
) -> Result<Track> {
    let (timescale, duration) = {
        let mut c = Cur::new(need(mdia, b"mdhd", "mdia")?, "mdhd");
        if c.version()? == 1 {
            c.take(16)?;
            (c.u32()?, c.u64()?)
        } else {
            c.take(8)?;
            (c.u32()?, c.u32()? as u64)
        }
    };
    if timescale == 0 {
        return Err(corrupt("the video track's timescale is 0"));
    }
    let minf = children(need(mdia, b"minf", "mdia")?)?;
    let stbl = children(need(&minf, b"stbl", "minf")?)?;
    let entry = sample_entry(need(&stbl, b"stsd", "stbl")?)?;
    let shift = edit_shift(tk, timescale, movie_timescale)?;
    let table = SampleTable::parse(&stbl)?;
    let (stts_total, stts_constant) = table.duration_summary();
    let samples = table.samples(shift)?;
    Ok(Track {
        codec: entry.codec,
        width: entry.width,
        height: entry.height,
        timescale,
        duration,
        pix_fmt: entry.pix_fmt,
        av1: entry.av1,
        samples,
        stts_total,
        stts_constant,
    })
}

struct Entry {
    codec: String,
    width: usize,
    height: usize,
    pix_fmt: String,
    av1: Option<Av1Config>,
}

/// The first sample description: a VisualSampleEntry (ISO 14496-12 §12.1.3) and its
/// configuration child box.
fn sample_entry(stsd: &[u8]) -> Result<Entry> {
    let mut c = Cur::new(stsd, "stsd");
    c.version()?;
    if c.u32()? == 0 {
        return Err(corrupt("stsd has no sample entry"));
    }
    let boxes = children(c.b)?;
    let (fourcc, body) = boxes
        .first()
        .ok_or_else(|| corrupt("stsd has no sample entry"))?;
    let mut e = Cur::new(body, "visual sample entry");
    e.take(24)?; // reserved, data_reference_index, pre_defined, reserved
    let width = e.u16()? as usize;
    let height = e.u16()? as usize;
    e.take(50)?; // resolutions, reserved, frame_count, compressorname, depth, pre_defined
    let config = children(e.b).unwrap_or_default();
    let fourcc = String::from_utf8_lossy(fourcc).into_owned();
    let mut av1 = None;
    let mut pix_fmt = String::new();
    let codec = match fourcc.as_str() {
        "av01" => {
            let cfg = av1_config(need(&config, b"av1C", "av01 sample entry")?)?;
            pix_fmt = cfg.pix_fmt();
            av1 = Some(cfg);
            "av1".to_string()
        }
        "avc1" | "avc3" => {
            if let Some(avcc) = child(&config, b"avcC") {
                pix_fmt = avc_pix_fmt(avcc);
            }
            "h264".to_string()
        }
        "hvc1" | "hev1" => {
            if let Some(hvcc) = child(&config, b"hvcC") {
                pix_fmt = hevc_pix_fmt(hvcc);
            }
            "hevc".to_string()
        }
        "mp4v" => child(&config, b"esds")
            .and_then(esds_codec)
            .unwrap_or("mpeg4")
            .to_string(),
        "vp09" => "vp9".to_string(),
        "vp08" => "vp8".to_string(),
        "mjpa" | "jpeg" => "mjpeg".to_string(),
        other => other.trim().to_string(),
    };
    Ok(Entry {
        codec,
        width,
        height,
        pix_fmt,
        av1,
    })
}

fn av1_config(b: &[u8]) -> Result<Av1Config> {
    let mut c = Cur::new(b, "av1C");
    let marker = c.u8()?;
    if marker & 0x80 == 0 {
        return Err(corrupt("av1C has no marker bit"));
    }
    c.u8()?; // seq_profile, seq_level_idx_0
    let f = c.u8()?;
    c.u8()?; // initial_presentation_delay
    Ok(Av1Config {
        high_bitdepth: f & 0x40 != 0,
        twelve_bit: f & 0x20 != 0,
        monochrome: f & 0x10 != 0,
        subsampling_x: f & 0x08 != 0,
        subsampling_y: f & 0x04 != 0,
        config_obus: c.b.to_vec(),
    })
}

/// Chroma format and bit depth from an avcC's high-profile extension (ISO 14496-15 §5.3.3.1),
/// present for profiles 100 and up; empty when the record does not say.
fn avc_pix_fmt(b: &[u8]) -> String {
    let parse = || -> Option<String> {
        let profile = *b.get(1)?;
        let mut i = 5;
        let n_sps = (*b.get(i)? & 0x1f) as usize;
        i += 1;
        for _ in 0..n_sps {
            let len = u16::from_be_bytes([*b.get(i)?, *b.get(i + 1)?]) as usize;
            i += 2 + len;
        }
        let n_pps = *b.get(i)? as usize;
        i += 1;
        for _ in 0..n_pps {
            let len = u16::from_be_bytes([*b.get(i)?, *b.get(i + 1)?]) as usize;
            i += 2 + len;
        }
        if !matches!(profile, 100 | 110 | 122 | 144) {
            // Baseline / main / extended profiles are always 8-bit 4:2:0.
            return Some("yuv420p".into());
        }
        let chroma = *b.get(i)? & 3;
        let depth = (*b.get(i + 1)? & 7) + 8;
        Some(yuv_name(chroma, depth))
    };
    parse().unwrap_or_default()
}

/// Chroma format and bit depth from an hvcC (ISO 14496-15 §8.3.3.1).
fn hevc_pix_fmt(b: &[u8]) -> String {
    match (b.get(16), b.get(17)) {
        (Some(&chroma), Some(&depth)) => yuv_name(chroma & 3, (depth & 7) + 8),
        _ => String::new(),
    }
}

fn yuv_name(chroma_format_idc: u8, depth: u8) -> String {
    let base = match chroma_format_idc {
        0 => "gray",
        1 => "yuv420p",
        2 => "yuv422p",
        _ => "yuv444p",
    };
    match depth {
        8 => base.to_string(),
        d => format!("{base}{d}le"),
    }
}

/// The codec of an `mp4v` entry from its decoder config's objectTypeIndication (ISO 14496-1).
fn esds_codec(esds: &[u8]) -> Option<&'static str> {
    // version/flags, then ES_Descriptor (tag 3) containing DecoderConfigDescriptor (tag 4).
    let mut i = 4;
    let descriptor = |i: &mut usize, tag: u8| -> Option<()> {
        if *esds.get(*i)? != tag {
            return None;
        }
        *i += 1;
        for _ in 0..4 {
            let b = *esds.get(*i)?;
            *i += 1;
            if b & 0x80 == 0 {
                break;
            }
        }
        Some(())
    };
    descriptor(&mut i, 3)?;
    let flags = *esds.get(i + 2)?;
    i += 3;
    if flags & 0x80 != 0 {
        i += 2;
    }
    if flags & 0x40 != 0 {
        i += 1 + *esds.get(i)? as usize;
    }
    if flags & 0x20 != 0 {
        i += 2;
    }
    descriptor(&mut i, 4)?;
    Some(match *esds.get(i)? {
        0x20 => "mpeg4",
        0x21 => "h264",
        0x60..=0x65 => "mpeg2video",
        0x6a => "mpeg1video",
        0x6c => "mjpeg",
        _ => return None,
    })
}

/// The presentation-time shift of the track's edit list (ISO 14496-12 §8.6.6), as FFmpeg's mov
/// demuxer applies it for the common single-edit case: leading empty edits delay the track, the
/// first media edit's `media_time` is presented at that delay.
fn edit_shift(tk: &[([u8; 4], &[u8])], timescale: u32, movie_timescale: u32) -> Result<i64> {
    let Some(elst) = child(tk, b"edts")
        .map(children)
        .transpose()?
        .and_then(|e| child(&e, b"elst").map(|b| b.to_vec()))
    else {
        return Ok(0);
    };
    let mut c = Cur::new(&elst, "elst");
    let v = c.version()?;
    let n = c.u32()?;
    let n = c.check_entries(n, if v == 1 { 20 } else { 12 })?;
    let mut delay = 0i64;
    for _ in 0..n {
        let (dur, media_time) = if v == 1 {
            (c.u64()? as i64, c.u64()? as i64)
        } else {
            (c.u32()? as i64, c.u32()? as i32 as i64)
        };
        c.take(4)?; // media_rate
        if media_time == -1 {
            delay += dur;
            continue;
        }
        let delay_ts = if movie_timescale > 0 {
            delay * timescale as i64 / movie_timescale as i64
        } else {
            0
        };
        return Ok(delay_ts - media_time);
    }
    Ok(0)
}

struct SampleTable {
    /// (count, delta)
    stts: Vec<(u32, u32)>,
    /// (count, offset)
    ctts: Vec<(u32, i32)>,
    /// 1-based sync sample numbers; `None`: every sample is a sync sample.
    stss: Option<Vec<u32>>,
    /// (first_chunk, samples_per_chunk)
    stsc: Vec<(u32, u32)>,
    sizes: Vec<u32>,
    chunk_offsets: Vec<u64>,
}

impl SampleTable {
    fn parse(stbl: &[([u8; 4], &[u8])]) -> Result<Self> {
        let stts = {
            let mut c = Cur::new(need(stbl, b"stts", "stbl")?, "stts");
            c.version()?;
            let n = c.u32()?;
            let n = c.check_entries(n, 8)?;
            (0..n)
                .map(|_| Ok((c.u32()?, c.u32()?)))
                .collect::<Result<Vec<_>>>()?
        };
        let ctts = match child(stbl, b"ctts") {
            None => Vec::new(),
            Some(b) => {
                let mut c = Cur::new(b, "ctts");
                c.version()?;
                let n = c.u32()?;
                let n = c.check_entries(n, 8)?;
                // Version 0 offsets are unsigned in the spec, but FFmpeg reads them as signed.
                (0..n)
                    .map(|_| Ok((c.u32()?, c.u32()? as i32)))
                    .collect::<Result<Vec<_>>>()?
            }
        };
        let stss = match child(stbl, b"stss") {
            None => None,
            Some(b) => {
                let mut c = Cur::new(b, "stss");
                c.version()?;
                let n = c.u32()?;
                let n = c.check_entries(n, 4)?;
                Some((0..n).map(|_| c.u32()).collect::<Result<Vec<_>>>()?)
            }
        };
        let stsc = {
            let mut c = Cur::new(need(stbl, b"stsc", "stbl")?, "stsc");
            c.version()?;
            let n = c.u32()?;
            let n = c.check_entries(n, 12)?;
            (0..n)
                .map(|_| {
                    let first = c.u32()?;
                    let per = c.u32()?;
                    c.u32()?;
                    Ok((first, per))
                })
                .collect::<Result<Vec<_>>>()?
        };
        let sizes = {
            let mut c = Cur::new(need(stbl, b"stsz", "stbl")?, "stsz");
            c.version()?;
            let fixed = c.u32()?;
            let n = c.u32()?;
            if fixed != 0 {
                vec![fixed; n as usize]
            } else {
                let n = c.check_entries(n, 4)?;
                (0..n).map(|_| c.u32()).collect::<Result<Vec<_>>>()?
            }
        };
        let chunk_offsets = if let Some(b) = child(stbl, b"stco") {
            let mut c = Cur::new(b, "stco");
            c.version()?;
            let n = c.u32()?;
            let n = c.check_entries(n, 4)?;
            (0..n)
                .map(|_| Ok(c.u32()? as u64))
                .collect::<Result<Vec<_>>>()?
        } else {
            let mut c = Cur::new(need(stbl, b"co64", "stbl (no stco)")?, "co64");
            c.version()?;
            let n = c.u32()?;
            let n = c.check_entries(n, 8)?;
            (0..n).map(|_| c.u64()).collect::<Result<Vec<_>>>()?
        };
        Ok(SampleTable {
            stts,
            ctts,
            stss,
            stsc,
            sizes,
            chunk_offsets,
        })
    }

    fn duration_summary(&self) -> (u64, Option<u32>) {
        let total = self.stts.iter().map(|&(n, d)| n as u64 * d as u64).sum();
        let constant = match self.stts.as_slice() {
            [(_, d)] => Some(*d),
            [(_, d), (1, _)] => Some(*d),
            _ => None,
        };
        (total, constant)
    }

    /// Every sample in decode order, with its file offset, presentation time and sync flag.
    fn samples(&self, pts_shift: i64) -> Result<Vec<Sample>> {
        let n = self.sizes.len();
        let mut out = Vec::with_capacity(n);
        // Offsets: walk the chunks, each run of stsc covering chunks first..next_first.
        let mut sample = 0usize;
        for (run, &(first, per)) in self.stsc.iter().enumerate() {
            let end_chunk = self
                .stsc
                .get(run + 1)
                .map_or(self.chunk_offsets.len() as u64, |&(f, _)| f as u64 - 1);
            if first == 0 || (first as u64 - 1) > end_chunk {
                return Err(corrupt(format!("stsc entry {run} has first chunk {first}")));
            }
            for chunk in (first as u64 - 1)..end_chunk {
                let mut off = *self.chunk_offsets.get(chunk as usize).ok_or_else(|| {
                    corrupt(format!(
                        "stsc refers to chunk {} of {}",
                        chunk + 1,
                        self.chunk_offsets.len()
                    ))
                })?;
                for _ in 0..per {
                    let Some(&size) = self.sizes.get(sample) else {
                        break;
                    };
                    out.push(Sample {
                        offset: off,
                        size,
                        pts: 0,
                        sync: self.stss.is_none(),
                    });
                    off += size as u64;
                    sample += 1;
                }
            }
        }
        if out.len() != n {
            return Err(corrupt(format!(
                "the chunk tables place {} of the {n} samples",
                out.len()
            )));
        }
        // Decode times (stts) plus composition offsets (ctts).
        let mut dts = 0i64;
        let mut deltas = self
            .stts
            .iter()
            .flat_map(|&(c, d)| std::iter::repeat_n(d, c as usize));
        let mut offsets = self
            .ctts
            .iter()
            .flat_map(|&(c, o)| std::iter::repeat_n(o, c as usize));
        for s in out.iter_mut() {
            s.pts = dts + offsets.next().unwrap_or(0) as i64 + pts_shift;
            dts += deltas.next().unwrap_or(0) as i64;
        }
        if let Some(stss) = &self.stss {
            for &k in stss {
                if let Some(s) = (k as usize).checked_sub(1).and_then(|i| out.get_mut(i)) {
                    s.sync = true;
                }
            }
        }
        Ok(out)
    }
}
