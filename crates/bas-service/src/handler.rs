//! What the server does with one request, independent of the transport: parse and validate the
//! payload, dispatch to bas-gate's `Calibrator` (or the probe, or info), and write the response.
//! Every failure becomes an error response; nothing here panics on request data.

use crate::stats::LatencyWindow;
use crate::wire::{
    self, RequestHeader, ResponseHeader, WireError, WireTrace, kind, mask_kind, section, status,
};
use bas_gate::{BackgroundAttenuation, Calibrator, Probe, ProbeMask};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::time::Instant;

/// Where the handler writes a response payload: the server's shared-memory loan, or a `Vec` (the
/// other transports, tests).
pub trait ResponseSink {
    /// `len` bytes to write the response payload into; asking again replaces the earlier ones
    /// (an error found after the action's slots were taken).
    fn payload(&mut self, len: usize) -> Result<&mut [u8], WireError>;
}

impl ResponseSink for Vec<u8> {
    fn payload(&mut self, len: usize) -> Result<&mut [u8], WireError> {
        self.clear();
        self.resize(len, 0);
        Ok(self)
    }
}

/// Static facts about the served checkpoint and configuration, answered by `info`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ServerInfo {
    pub protocol_version: u16,
    pub service: String,
    pub checkpoint: serde_json::Value,
    pub modes: Vec<&'static str>,
    pub gate: bas_gate::GateConfig,
    pub max_clients: usize,
    pub max_request_bytes: usize,
    pub wait: String,
    pub bas_version: &'static str,
}

pub struct Handler {
    calibrator: Arc<Calibrator>,
    canonical: Probe,
    reference: Probe,
    info: ServerInfo,
    started: Instant,
    served: u64,
    errors: u64,
    panicked: u64,
    /// `prepare` hints taken (the server answers none).
    hints: u64,
    /// Forwards computed again to warm the cache (`warm`).
    warmups: u64,
    /// The outcome of the last SIGHUP reload (None: none yet).
    last_reload: Option<serde_json::Value>,
    latency: LatencyWindow,
    /// With `keep_for_warmup`: the last calibrate request answered, which `warm` computes again.
    warmup: Option<Warmup>,
    /// Reused while reading a request: its text, and sections that had to be copied.
    scratch: wire::DecodeScratch,
    /// The action, for a sink whose bytes are not 4-byte aligned (and the warm-up).
    action: Vec<f32>,
}

/// The kept request, in u64 words so that its f32 sections are read in place as a loan's are.
#[derive(Default)]
struct Warmup {
    header: Option<RequestHeader>,
    words: Vec<u64>,
    len: usize,
    out: Vec<u8>,
}

impl Warmup {
    fn keep(&mut self, h: &RequestHeader, payload: &[u8]) {
        self.header = Some(*h);
        self.words.clear();
        self.words.resize(payload.len().div_ceil(8), 0);
        self.len = payload.len();
        bytemuck::cast_slice_mut::<u64, u8>(&mut self.words)[..payload.len()]
            .copy_from_slice(payload);
    }
}

impl Handler {
    pub fn new(calibrator: Arc<Calibrator>, info: ServerInfo) -> Self {
        Self {
            calibrator,
            canonical: Probe::new(BackgroundAttenuation::default()),
            reference: Probe::new(BackgroundAttenuation::reference()),
            info,
            started: Instant::now(),
            served: 0,
            errors: 0,
            panicked: 0,
            hints: 0,
            warmups: 0,
            last_reload: None,
            latency: LatencyWindow::new(1024),
            warmup: None,
            scratch: wire::DecodeScratch::default(),
            action: Vec::new(),
        }
    }

    /// Keeps a copy of each calibrate request answered so that `warm` can compute it again (the
    /// cadence wait warms the forward just before a client's next chunk is due).
    pub fn keep_for_warmup(&mut self) {
        self.warmup.get_or_insert_with(Warmup::default);
    }

    /// Computes the last calibrate request again and throws the answer away, so that the next
    /// one finds the calibrator's weights and scratch in cache (after 50-200 ms of idling the
    /// forward takes 10-20x its back-to-back time). Counted as `warmups` in `bas info`; nothing
    /// without a request yet.
    pub fn warm(&mut self) {
        let Some(mut w) = self.warmup.take() else { return };
        if let Some(h) = w.header {
            self.warmups += 1;
            let mut resp = ResponseHeader::default();
            let payload = &bytemuck::cast_slice(&w.words)[..w.len];
            let _ = guarded(&h, || self.calibrate(&h, payload, &mut w.out, &mut resp));
        }
        self.warmup = Some(w);
    }

    /// Swaps in a reloaded checkpoint; requests after this call use it.
    pub fn replace(&mut self, calibrator: Arc<Calibrator>, checkpoint_info: serde_json::Value) {
        self.calibrator = calibrator;
        self.info.checkpoint = checkpoint_info;
        self.last_reload = Some(
            serde_json::json!({"ok": true, "at_uptime_s": self.started.elapsed().as_secs_f64()}),
        );
    }

    /// Records a reload that failed (the previous checkpoint keeps serving), for `info`.
    pub fn reload_failed(&mut self, error: &str) {
        self.last_reload = Some(
            serde_json::json!({"ok": false, "error": error, "at_uptime_s": self.started.elapsed().as_secs_f64()}),
        );
    }

    /// A `prepare` hint was taken (counted for `bas info`).
    pub fn hinted(&mut self) {
        self.hints += 1;
    }

    pub fn info(&self) -> &ServerInfo {
        &self.info
    }

    /// Handles one request; the response payload goes into `out`.
    pub fn handle(
        &mut self,
        h: &RequestHeader,
        payload: &[u8],
        out: &mut impl ResponseSink,
    ) -> ResponseHeader {
        let t0 = Instant::now();
        let mut resp = ResponseHeader {
            magic: wire::MAGIC,
            version: wire::PROTOCOL_VERSION,
            kind: h.kind,
            request_id: h.request_id,
            ..Default::default()
        };
        let result = guarded(h, || {
            wire::check_request_header(h)?;
            if payload.len() > self.info.max_request_bytes {
                return Err(WireError::new(
                    status::TOO_LARGE,
                    format!(
                        "a payload of {} exceeds the server's maximum of {} (bas serve --max-request-bytes)",
                        crate::error::bytes(payload.len()),
                        crate::error::bytes(self.info.max_request_bytes)
                    ),
                ));
            }
            match h.kind {
                kind::CALIBRATE => self.calibrate(h, payload, out, &mut resp),
                kind::PROBE => self.probe(h, payload, out, &mut resp),
                kind::INFO => {
                    let v = self.info_json().to_string();
                    out.payload(v.len())?.copy_from_slice(v.as_bytes());
                    Ok(())
                }
                k => Err(WireError::new(
                    status::BAD_KIND,
                    format!(
                        "request kind {k} is unknown, expected 1 (calibrate), 2 (probe) or 3 (info)"
                    ),
                )),
            }
        });
        if matches!(&result, Err(e) if e.status == status::INTERNAL) {
            self.panicked += 1;
        }
        match result {
            Ok(()) => {
                self.served += 1;
                let us = t0.elapsed().as_secs_f64() * 1e6;
                resp.trace.server_us = us as f32;
                if h.kind == kind::CALIBRATE {
                    self.latency.push(us);
                    if let Some(w) = &mut self.warmup {
                        w.keep(h, payload);
                    }
                }
            }
            Err(e) => {
                self.errors += 1;
                tracing::warn!(
                    request_id = h.request_id,
                    kind = h.kind,
                    status = e.status,
                    "refused: {}",
                    e.message
                );
                resp.status = e.status;
                resp.rows = 0;
                resp.cols = 0;
                resp.trace = WireTrace::default();
                match out.payload(e.message.len()) {
                    Ok(dst) => dst.copy_from_slice(e.message.as_bytes()),
                    Err(no) => tracing::warn!(request_id = h.request_id, "{}", no.message),
                }
            }
        }
        resp
    }

    /// Reads the request in place and writes the action straight into the response's slots.
    fn calibrate(
        &mut self,
        h: &RequestHeader,
        payload: &[u8],
        out: &mut impl ResponseSink,
        resp: &mut ResponseHeader,
    ) -> Result<(), WireError> {
        let req = wire::decode_calibrate(h, payload, &mut self.scratch)?;
        let n = req.base.as_slice().len();
        let dst = out.payload(n * 4)?; // n * 4 is the base section's length, a u32
        let refused = |e: bas_gate::GateError| WireError::new(status::BAD_REQUEST, e.to_string());
        let trace = match bytemuck::try_cast_slice_mut::<u8, f32>(dst) {
            Ok(slots) if cfg!(target_endian = "little") => {
                self.calibrator.calibrate_into(&req, slots).map_err(refused)?
            }
            _ => {
                self.action.resize(n, 0.0);
                let t = self.calibrator.calibrate_into(&req, &mut self.action).map_err(refused)?;
                wire::write_f32s(out.payload(n * 4)?, &self.action);
                t
            }
        };
        resp.rows = h.rows;
        resp.cols = h.cols;
        // server_us is set when the response goes out.
        resp.trace = WireTrace { server_us: 0.0, ..WireTrace::from(&trace) };
        Ok(())
    }

    fn probe(
        &self,
        h: &RequestHeader,
        payload: &[u8],
        out: &mut impl ResponseSink,
        resp: &mut ResponseHeader,
    ) -> Result<(), WireError> {
        let bad = |m: String| WireError::new(status::BAD_REQUEST, m);
        let s = wire::split_sections(&h.sections, payload)?;
        let (w, hh) = (h.cols as usize, h.rows as usize);
        let ids;
        let keep;
        let mask = match h.mask_kind {
            mask_kind::NONE => ProbeMask::None,
            mask_kind::BINARY => ProbeMask::Binary(s[section::MASK]),
            mask_kind::IDS => {
                ids = wire::u32s("id image", s[section::MASK])?;
                keep = wire::u32s("ids to keep", s[section::KEEP_IDS])?;
                ProbeMask::Ids { ids: &ids, keep: &keep }
            }
            k => {
                return Err(bad(format!(
                    "mask kind {k} is unknown, expected 0 (none), 1 (u8 mask) or 2 (id image)"
                )));
            }
        };
        let probe = match h.attenuation {
            0 => &self.canonical,
            1 => &self.reference,
            a => {
                return Err(bad(format!(
                    "attenuation {a} is unknown, expected 0 (canonical) or 1 (reference)"
                )));
            }
        };
        let dst = out.payload(s[section::IMAGE].len())?;
        probe.apply_into(s[section::IMAGE], w, hh, mask, dst).map_err(|e| bad(e.to_string()))?;
        resp.rows = h.rows;
        resp.cols = h.cols;
        Ok(())
    }

    pub fn info_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(&self.info).unwrap_or_default();
        let (p50, p95) = self.latency.p50_p95();
        v["latency"] =
            serde_json::json!({ "window": self.latency.len(), "p50_us": p50, "p95_us": p95 });
        v["requests_served"] = self.served.into();
        v["requests_refused"] = self.errors.into();
        v["requests_panicked"] = self.panicked.into();
        v["prepare_hints"] = self.hints.into();
        v["warmups"] = self.warmups.into();
        v["sections_copied"] = self.scratch.copied_sections.into();
        v["last_reload"] = self.last_reload.clone().unwrap_or_default();
        v["uptime_s"] = self.started.elapsed().as_secs_f64().into();
        v
    }
}

/// Runs one request's work so that a panic in it (a bug, never expected) becomes an `INTERNAL`
/// error reply for that request instead of taking the server and every other client down.
/// Nothing the handler keeps between requests is written before the work succeeds, so the state
/// after a caught panic is the state before the request.
fn guarded(
    h: &RequestHeader,
    work: impl FnOnce() -> Result<(), WireError>,
) -> Result<(), WireError> {
    catch_unwind(AssertUnwindSafe(work)).unwrap_or_else(|panic| {
        let what = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic without a message".into());
        tracing::error!(request_id = h.request_id, kind = h.kind, "request panicked: {what}");
        Err(WireError::new(status::INTERNAL, format!("the server failed on this request ({what}); it was not applied and the server keeps serving")))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_in_a_request_becomes_an_internal_error_reply() {
        let h = RequestHeader { request_id: 42, ..Default::default() };
        let e = guarded(&h, || panic!("index out of bounds")).unwrap_err();
        assert_eq!(e.status, status::INTERNAL);
        assert!(e.message.contains("index out of bounds"), "{}", e.message);
        let e = guarded(&h, || std::panic::panic_any(format!("owned {}", 7))).unwrap_err();
        assert!(e.message.contains("owned 7"), "{}", e.message);
        assert!(guarded(&h, || Ok(())).is_ok());
        let e = guarded(&h, || Err(WireError::new(status::BAD_REQUEST, "no"))).unwrap_err();
        assert_eq!(e.status, status::BAD_REQUEST);
    }
}
