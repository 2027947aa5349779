//! The same calibration served over WebSocket + msgpack-numpy, the way OpenPI serves policies: a
//! metadata frame on connect, then one binary frame per request and per response, errors as text
//! frames. It is the latency baseline of `bas bench latency` (measured side by side with the
//! shared-memory transport) and the framing `bas proxy` speaks.
//!
//! Request: {"actions": ndarray [H, D] f32/f64, "prompt": str, "mode"?: str, "step"?: int,
//! "chunk_index"?: int}. Response: {"actions": ndarray [H, D] f32, "bas_timing": {"server_us",
//! "calibration_us"}}.

use crate::error::{Result, ServiceError};
use crate::msgpack_numpy::{self as mnp, get};
use bas_core::ActionChunk;
use bas_gate::{Calibrator, Instruction, Mode, Request};
use rmpv::Value;
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use tungstenite::{Message, WebSocket};

/// Serves until `stop` is set (checked between connections and between frames).
pub fn serve(
    listener: TcpListener,
    calibrator: Arc<Calibrator>,
    metadata: Value,
    stop: Arc<AtomicBool>,
) -> Result<()> {
    listener.set_nonblocking(true).map_err(|e| ServiceError::WebSocket(e.to_string()))?;
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let (cal, meta, stop) = (calibrator.clone(), metadata.clone(), stop.clone());
                std::thread::spawn(move || {
                    if let Err(e) = connection(stream, &cal, &meta, &stop) {
                        tracing::debug!("websocket connection ended: {e}");
                    }
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(std::time::Duration::from_millis(5))
            }
            Err(e) => return Err(ServiceError::WebSocket(format!("accept: {e}"))),
        }
    }
    Ok(())
}

fn connection(
    stream: TcpStream,
    cal: &Calibrator,
    metadata: &Value,
    stop: &AtomicBool,
) -> Result<()> {
    stream
        .set_nonblocking(false)
        .and_then(|()| stream.set_nodelay(true))
        .map_err(|e| ServiceError::WebSocket(e.to_string()))?;
    let mut ws = tungstenite::accept(stream)
        .map_err(|e| ServiceError::WebSocket(format!("handshake: {e}")))?;
    ws.send(Message::Binary(mnp::pack(metadata).into())).map_err(ws_err)?;
    while !stop.load(Ordering::Relaxed) {
        let msg = ws.read().map_err(ws_err)?;
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Close(_) => return Ok(()),
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            Message::Text(_) => {
                ws.send(Message::text("expected a binary msgpack frame")).map_err(ws_err)?;
                continue;
            }
        };
        let t0 = Instant::now();
        match answer(cal, &bytes, t0) {
            Ok(v) => ws.send(Message::Binary(mnp::pack(&v).into())).map_err(ws_err)?,
            Err(e) => ws.send(Message::text(e)).map_err(ws_err)?,
        }
    }
    Ok(())
}

fn ws_err(e: tungstenite::Error) -> ServiceError {
    ServiceError::WebSocket(e.to_string())
}

fn answer(cal: &Calibrator, bytes: &[u8], t0: Instant) -> std::result::Result<Value, String> {
    let obs = mnp::unpack(bytes)?;
    let arr = mnp::as_ndarray(get(&obs, "actions").ok_or("request has no `actions`")?)?;
    let (h, d) = match arr.shape.as_slice() {
        [h, d] => (*h, *d),
        [d] => (1, *d),
        s => return Err(format!("`actions` must be [H, D] or [D], got shape {s:?}")),
    };
    let base = ActionChunk::new(h, d, arr.to_f32()?).map_err(|e| e.to_string())?;
    let prompt =
        get(&obs, "prompt").and_then(Value::as_str).ok_or("request has no `prompt` string")?;
    let mode: Mode = get(&obs, "mode")
        .and_then(Value::as_str)
        .unwrap_or("core")
        .parse()
        .map_err(|e: bas_gate::GateError| e.to_string())?;
    let step = get(&obs, "step").and_then(Value::as_u64).unwrap_or(0);
    let chunk_index = get(&obs, "chunk_index").and_then(Value::as_u64).unwrap_or(0);
    let episode_seed = get(&obs, "episode_seed").and_then(Value::as_u64).unwrap_or(0);
    let req = Request {
        mode,
        step,
        chunk_index,
        episode_seed,
        base: base.view(),
        instruction: Some(Instruction::Text(prompt)),
        probe_action: None,
        visual: None,
    };
    let r = cal.calibrate(&req).map_err(|e| e.to_string())?;
    let server_us = t0.elapsed().as_secs_f64() * 1e6;
    Ok(Value::Map(vec![
        (Value::from("actions"), mnp::ndarray_f32(r.action.as_slice(), &[h, d])),
        (
            Value::from("bas_timing"),
            Value::Map(vec![
                (Value::from("server_us"), Value::F64(server_us)),
                (Value::from("calibration_us"), Value::F64(r.trace.timing_ms.calibration * 1e3)),
            ]),
        ),
    ]))
}

/// A synchronous client of `serve` (and of any OpenPI-style server).
pub struct WsClient {
    ws: WebSocket<TcpStream>,
    pub metadata: Value,
}

pub struct WsCalibrated {
    pub action: Vec<f32>,
    pub server_us: f64,
    pub calibration_us: f64,
}

impl WsClient {
    pub fn connect(addr: &str) -> Result<Self> {
        let stream = TcpStream::connect(addr)
            .map_err(|e| ServiceError::Unavailable(format!("ws://{addr}: {e}")))?;
        stream.set_nodelay(true).map_err(|e| ServiceError::WebSocket(e.to_string()))?;
        let (mut ws, _) = tungstenite::client(format!("ws://{addr}/"), stream)
            .map_err(|e| ServiceError::WebSocket(format!("handshake: {e}")))?;
        let metadata = match ws.read().map_err(ws_err)? {
            Message::Binary(b) => mnp::unpack(&b).map_err(ServiceError::WebSocket)?,
            other => {
                return Err(ServiceError::WebSocket(format!(
                    "expected the metadata frame, got {other:?}"
                )));
            }
        };
        Ok(Self { ws, metadata })
    }

    pub fn calibrate(
        &mut self,
        base: &[f32],
        horizon: usize,
        dim: usize,
        prompt: &str,
        mode: Mode,
    ) -> Result<WsCalibrated> {
        let req = Value::Map(vec![
            (Value::from("actions"), mnp::ndarray_f32(base, &[horizon, dim])),
            (Value::from("prompt"), Value::from(prompt)),
            (Value::from("mode"), Value::from(mode.as_str())),
        ]);
        self.ws.send(Message::Binary(mnp::pack(&req).into())).map_err(ws_err)?;
        match self.ws.read().map_err(ws_err)? {
            Message::Binary(b) => {
                let v = mnp::unpack(&b).map_err(ServiceError::WebSocket)?;
                let arr =
                    mnp::as_ndarray(get(&v, "actions").ok_or_else(|| {
                        ServiceError::WebSocket("response has no actions".into())
                    })?)
                    .map_err(ServiceError::WebSocket)?;
                let timing = get(&v, "bas_timing");
                let num = |k: &str| {
                    timing.and_then(|t| get(t, k)).and_then(Value::as_f64).unwrap_or(f64::NAN)
                };
                Ok(WsCalibrated {
                    action: arr.to_f32().map_err(ServiceError::WebSocket)?,
                    server_us: num("server_us"),
                    calibration_us: num("calibration_us"),
                })
            }
            Message::Text(t) => Err(ServiceError::Refused {
                status: crate::wire::status::BAD_REQUEST,
                status_name: "invalid request",
                message: t.to_string(),
            }),
            other => Err(ServiceError::WebSocket(format!("unexpected frame {other:?}"))),
        }
    }
}
