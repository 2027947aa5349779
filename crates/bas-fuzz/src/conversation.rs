//! `proxy_conversation`: the real `bas proxy` (in this process, on loopback) in front of a scripted
//! upstream, driven by one openpi client through a sequence of frames the input chooses.
//!
//! Each observation carries its own id and tells the upstream how to misbehave on it (answer once,
//! twice, late, never, with an error, a ping first, a close, bytes that are not msgpack, no
//! `actions`, a stray frame on a later connection before or after its metadata, a second answer of
//! another id). The client also sends text frames, pings, garbage, observations without a prompt,
//! two observations before reading, and reconnects. The property: every binary frame the client
//! sends gets exactly one reply, in order; a binary reply is the upstream's answer to *that*
//! observation (its echoed id) calibrated exactly as the proxy's own code calibrates it; an
//! observation the upstream answered properly gets its answer (an error only where a stray frame
//! made the proxy drop a connection, which the client is told); and after all of it a good
//! observation gets its own answer.

use crate::calibrator;
use bas_gate::{Calibrator, Mode};
use bas_service::msgpack_numpy as mnp;
use bas_service::proxy::{self, ProxyConfig, calibrated_response};
use rmpv::Value;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;
use tungstenite::{Message, WebSocket};

/// The proxy's `--upstream-timeout` here: long enough that a proper answer is never late on a
/// loaded machine under a sanitizer, short enough for many executions.
const UPSTREAM_TIMEOUT: Duration = Duration::from_millis(300);
/// How long the client waits for any one reply before calling it lost.
const REPLY_WAIT: Duration = Duration::from_secs(5);
/// Most client operations read from one input, and most slow upstream behaviours (each costs an
/// upstream timeout) among them.
const MAX_OPS: usize = 10;
const MAX_SLOW: usize = 2;

/// What the scripted upstream does with one observation (the observation's `fuzz/upstream`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Upstream {
    Answer,
    AnswerTwice,
    AnswerLate,
    NeverAnswer,
    TextError,
    PingFirst,
    Close,
    NotMsgpack,
    NoActions,
    StrayAfterMetadataNext,
    StrayBeforeMetadataNext,
    AnswerSlowly,
    AnswerThenOther,
}

const BEHAVIOURS: [Upstream; 13] = [
    Upstream::Answer,
    Upstream::AnswerTwice,
    Upstream::AnswerLate,
    Upstream::NeverAnswer,
    Upstream::TextError,
    Upstream::PingFirst,
    Upstream::Close,
    Upstream::NotMsgpack,
    Upstream::NoActions,
    Upstream::StrayAfterMetadataNext,
    Upstream::StrayBeforeMetadataNext,
    Upstream::AnswerSlowly,
    Upstream::AnswerThenOther,
];

impl Upstream {
    fn code(self) -> i64 {
        BEHAVIOURS.iter().position(|&b| b == self).expect("listed") as i64
    }

    /// Whether the client must get the upstream's answer (else an error frame).
    fn answers(self) -> bool {
        !matches!(
            self,
            Upstream::AnswerLate
                | Upstream::NeverAnswer
                | Upstream::TextError
                | Upstream::Close
                | Upstream::NotMsgpack
                | Upstream::NoActions
        )
    }

    fn slow(self) -> bool {
        matches!(self, Upstream::AnswerLate | Upstream::NeverAnswer)
    }
}

/// A stray frame the next upstream connection sends around its metadata frame.
const STRAY_NONE: u8 = 0;
const STRAY_AFTER: u8 = 1;
const STRAY_BEFORE: u8 = 2;
static STRAY_NEXT: AtomicU8 = AtomicU8::new(STRAY_NONE);

/// The id a stray or second answer carries: no observation has it.
const STRAY_ID: i64 = -7;

/// The upstream's action chunk for observation `id` (10 x 7, distinct per id).
fn actions_of(id: i64) -> Vec<f32> {
    (0..70).map(|i| ((i as f32) * 0.1 + (id as f32) * 0.37).sin() * 0.5).collect()
}

/// The upstream's answer to observation `id`: its actions and the id echoed.
pub fn answer_bytes(id: i64) -> Vec<u8> {
    mnp::pack(&map(vec![
        ("actions", mnp::ndarray_f32(&actions_of(id), &[10, 7])),
        ("obs_id", Value::from(id)),
    ]))
}

fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// An openpi observation with an id and the upstream's behaviour for it.
pub fn observation(id: i64, prompt: &str, b: Upstream) -> Vec<u8> {
    mnp::pack(&map(vec![
        ("prompt", Value::from(prompt)),
        ("observation/state", mnp::ndarray_f32(&[0.0; 8], &[8])),
        ("fuzz/id", Value::from(id)),
        ("fuzz/upstream", Value::from(b.code())),
    ]))
}

/// One upstream connection: metadata (with a stray frame if one was asked for), then the one
/// observation it is sent, handled as that observation says.
fn upstream_connection(stream: TcpStream) {
    let Ok(mut ws) = tungstenite::accept(stream) else { return };
    let stray = Message::Binary(answer_bytes(STRAY_ID).into());
    let meta = Message::Binary(mnp::pack(&map(vec![("server", Value::from("scripted"))])).into());
    // Written together, so the stray frame is on the wire with the metadata (a frame that came
    // after the proxy sent an observation could not be told from its answer, by any proxy).
    let wrote = match STRAY_NEXT.swap(STRAY_NONE, Ordering::AcqRel) {
        STRAY_AFTER => ws.write(meta).and_then(|()| ws.write(stray)),
        STRAY_BEFORE => ws.write(stray).and_then(|()| ws.write(meta)),
        _ => ws.write(meta),
    };
    if wrote.and_then(|()| ws.flush()).is_err() {
        return;
    }
    let obs = loop {
        match ws.read() {
            Ok(Message::Binary(b)) => break b,
            Ok(Message::Close(_)) | Err(_) => return,
            Ok(_) => continue,
        }
    };
    let Ok(v) = mnp::unpack(&obs) else { return };
    let int = |k: &str| mnp::get(&v, k).and_then(Value::as_i64);
    let (Some(id), Some(code)) = (int("fuzz/id"), int("fuzz/upstream")) else {
        let _ = ws.send(Message::text("scripted upstream: no fuzz/id"));
        return hold(ws);
    };
    let b = BEHAVIOURS.get(code as usize).copied().unwrap_or(Upstream::Answer);
    let answer = || Message::Binary(answer_bytes(id).into());
    let _ = match b {
        Upstream::Answer => ws.send(answer()),
        Upstream::AnswerTwice => ws.send(answer()).and_then(|()| ws.send(answer())),
        Upstream::AnswerLate => {
            std::thread::sleep(UPSTREAM_TIMEOUT + Duration::from_millis(60));
            ws.send(answer())
        }
        Upstream::NeverAnswer => Ok(()),
        Upstream::TextError => ws.send(Message::text("scripted upstream: policy error")),
        Upstream::PingFirst => {
            ws.send(Message::Ping(vec![1, 2].into())).and_then(|()| ws.send(answer()))
        }
        Upstream::Close => ws.close(None).and_then(|()| ws.flush()),
        Upstream::NotMsgpack => ws.send(Message::Binary(vec![0xc1, 0x00, 0xff].into())),
        Upstream::NoActions => {
            ws.send(Message::Binary(mnp::pack(&map(vec![("obs_id", Value::from(id))])).into()))
        }
        Upstream::StrayAfterMetadataNext => {
            STRAY_NEXT.store(STRAY_AFTER, Ordering::Release);
            ws.send(answer())
        }
        Upstream::StrayBeforeMetadataNext => {
            STRAY_NEXT.store(STRAY_BEFORE, Ordering::Release);
            ws.send(answer())
        }
        Upstream::AnswerSlowly => {
            std::thread::sleep(UPSTREAM_TIMEOUT / 4);
            ws.send(answer())
        }
        Upstream::AnswerThenOther => {
            ws.send(answer()).and_then(|()| ws.send(Message::Binary(answer_bytes(STRAY_ID).into())))
        }
    };
    hold(ws)
}

/// Keeps the connection until the proxy closes it (what a server that never answers does).
fn hold(mut ws: WebSocket<TcpStream>) {
    while ws.read().is_ok() {}
}

/// The proxy's address and the calibrator that computes what its answers must be.
struct Harness {
    proxy: SocketAddr,
    cal: Calibrator,
    /// One conversation at a time: the stray flag is global.
    lock: Mutex<()>,
}

fn harness() -> &'static Harness {
    static H: OnceLock<Harness> = OnceLock::new();
    H.get_or_init(|| {
        let up = TcpListener::bind("127.0.0.1:0").expect("a loopback port for the upstream");
        let up_addr = up.local_addr().expect("its address");
        std::thread::spawn(move || {
            for s in up.incoming().flatten() {
                std::thread::spawn(move || upstream_connection(s));
            }
        });
        let cfg = ProxyConfig {
            upstream: format!("ws://{up_addr}"),
            listen: "127.0.0.1:0".into(),
            mode: Mode::Core,
            max_clients: 64,
            max_message_mib: 4,
            token: None,
            upstream_timeout: UPSTREAM_TIMEOUT.as_secs_f64(),
            handshake_timeout: 5.0,
            max_handshakes: 4,
        };
        let info = serde_json::json!({"id": "fuzz", "action_space": null});
        let p = proxy::bind(cfg, calibrator(), info).expect("the proxy binds");
        let addr = p.local_addr().expect("its address");
        std::thread::spawn(move || p.run());
        Harness { proxy: addr, cal: calibrator(), lock: Mutex::new(()) }
    })
}

/// One client connection to the proxy, and what the proxy's next chunk index on it is.
struct Client {
    ws: WebSocket<TcpStream>,
    chunk: u64,
}

impl Client {
    fn connect(addr: SocketAddr) -> Client {
        let stream = TcpStream::connect(addr).expect("the proxy accepts");
        stream.set_read_timeout(Some(REPLY_WAIT)).expect("a read timeout");
        let (mut ws, _) =
            tungstenite::client(format!("ws://{addr}/"), stream).expect("the proxy's handshake");
        match ws.read().expect("the proxy's metadata frame") {
            Message::Binary(b) => {
                let meta = mnp::unpack(&b).expect("metadata is msgpack");
                assert!(mnp::get(&meta, "bas_proxy").is_some(), "the proxy's metadata: {meta:?}");
            }
            other => panic!("the proxy sent {other:?} instead of its metadata"),
        }
        Client { ws, chunk: 0 }
    }

    fn close(&mut self) {
        let _ = self.ws.close(None);
        let _ = self.ws.flush();
    }

    fn send(&mut self, m: Message) {
        if matches!(m, Message::Binary(_)) {
            self.chunk += 1;
        }
        self.ws.send(m).expect("sending to the proxy");
    }

    /// The next data frame (pongs skipped), or a panic naming what was waited for.
    fn reply(&mut self, what: &str) -> Message {
        loop {
            match self.ws.read() {
                Ok(Message::Pong(_) | Message::Ping(_) | Message::Frame(_)) => continue,
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted => {
                    continue;
                }
                Ok(m) => return m,
                Err(e) => panic!("no reply to {what} within {REPLY_WAIT:?}: {e}"),
            }
        }
    }
}

/// What one sent observation must get back.
struct Sent {
    id: i64,
    prompt: String,
    behaviour: Upstream,
    chunk: u64,
}

/// The upstream behaviour a byte picks; a slow one (an upstream timeout each) only while the
/// input has used fewer than `MAX_SLOW`.
fn behaviour(byte: Option<u8>, slow: &mut usize) -> Upstream {
    let b = BEHAVIOURS[usize::from(byte.unwrap_or(0)) % BEHAVIOURS.len()];
    if b.slow() {
        if *slow >= MAX_SLOW {
            return Upstream::Answer;
        }
        *slow += 1;
    }
    b
}

/// The fuzz body: the input's bytes are the client's operations (see the module's docs).
pub fn proxy_conversation(data: &[u8]) {
    let h = harness();
    let _one = h.lock.lock().unwrap_or_else(|p| p.into_inner());
    STRAY_NEXT.store(STRAY_NONE, Ordering::Release);
    let mut c = Conversation { client: Client::connect(h.proxy), next_id: 0, stray_armed: false };
    let mut bytes = data.iter().copied();
    let mut slow = 0usize;
    for _ in 0..MAX_OPS {
        let Some(op) = bytes.next() else { break };
        match op % 8 {
            0 | 1 => {
                let s = c.observe(behaviour(bytes.next(), &mut slow));
                c.check(h, &s, "an observation");
            }
            2 => {
                let s1 = c.observe(behaviour(bytes.next(), &mut slow));
                let s2 = c.observe(behaviour(bytes.next(), &mut slow));
                c.check(h, &s1, "the first of two observations sent together");
                c.check(h, &s2, "the second of two observations sent together");
            }
            3 => {
                c.client.send(Message::text("not an observation"));
                match c.client.reply("a text frame") {
                    Message::Text(t) => assert!(t.contains("expected a binary msgpack"), "{t}"),
                    other => panic!("a text frame was answered with {other:?}"),
                }
            }
            4 => c.client.send(Message::Ping(vec![9].into())),
            5 => {
                // Bytes of the input's choosing (at most 15: too short to carry an id).
                let n = usize::from(bytes.next().unwrap_or(0) % 16);
                let junk: Vec<u8> = bytes.by_ref().take(n).collect();
                c.client.send(Message::Binary(junk.into()));
                match c.client.reply("a binary frame that is no observation") {
                    Message::Text(t) => assert!(!t.is_empty()),
                    other => panic!("a frame that is no observation was answered with {other:?}"),
                }
            }
            6 => {
                let prompt = [" \t\n", ""][usize::from(bytes.next().unwrap_or(0) % 2)];
                c.client.send(Message::Binary(observation(-1, prompt, Upstream::Answer).into()));
                match c.client.reply("an observation without a prompt") {
                    Message::Text(t) => assert!(t.contains("prompt"), "{t}"),
                    other => panic!("a blank prompt was answered with {other:?}"),
                }
            }
            _ => {
                c.client.close();
                c.client = Client::connect(h.proxy);
            }
        }
    }
    // Whatever happened, the next good observation gets its own answer (a stray frame still
    // armed may cost it an error, and then the one after it must be answered).
    let s = c.observe(Upstream::Answer);
    let retry = c.check(h, &s, "the last observation");
    if retry {
        let s = c.observe(Upstream::Answer);
        assert!(!c.check(h, &s, "the observation after the last"), "two errors in a row");
    }
    c.client.close();
}

/// One input's client and what it has sent.
struct Conversation {
    client: Client,
    next_id: i64,
    /// A stray frame before some upstream connection's metadata was asked for and may not have
    /// happened yet: the proxy drops that connection and the observation on it gets an error.
    stray_armed: bool,
}

impl Conversation {
    /// Sends a good observation with a new id.
    fn observe(&mut self, behaviour: Upstream) -> Sent {
        self.next_id += 1;
        let id = self.next_id;
        if behaviour == Upstream::StrayBeforeMetadataNext {
            self.stray_armed = true;
        }
        let prompt = format!("pick up the milk number {id} and place it in the basket");
        self.client.send(Message::Binary(observation(id, &prompt, behaviour).into()));
        Sent { id, prompt, behaviour, chunk: self.client.chunk - 1 }
    }

    /// Reads and checks the reply to `s`; whether it was an error excused by an armed stray frame.
    fn check(&mut self, h: &Harness, s: &Sent, what: &str) -> bool {
        match self.client.reply(what) {
            Message::Binary(b) => {
                assert!(
                    s.behaviour.answers(),
                    "{what} {} ({:?}) got a binary reply",
                    s.id,
                    s.behaviour
                );
                let got = mnp::unpack(&b).expect("the proxy's reply is msgpack");
                let echoed = mnp::get(&got, "obs_id").and_then(Value::as_i64);
                assert_eq!(echoed, Some(s.id), "{what} {} got the answer to {echoed:?}", s.id);
                let want = calibrated_response(
                    &answer_bytes(s.id),
                    &s.prompt,
                    &h.cal,
                    Mode::Core,
                    s.chunk,
                )
                .expect("the upstream's answer calibrates");
                assert_eq!(
                    actions(&got),
                    actions(&want),
                    "{what} {}: the calibrated actions",
                    s.id
                );
                false
            }
            Message::Text(t) => {
                assert!(!t.is_empty());
                if s.behaviour.answers() {
                    assert!(
                        std::mem::take(&mut self.stray_armed),
                        "{what} {} ({:?}) got an error: {t}",
                        s.id,
                        s.behaviour
                    );
                    return true;
                }
                false
            }
            other => panic!("{what} {}: the proxy sent {other:?}", s.id),
        }
    }
}

fn actions(v: &Value) -> Vec<f32> {
    let a = mnp::get(v, "actions").expect("a reply with actions");
    mnp::as_ndarray(a).expect("an ndarray").to_f32().expect("f32 values")
}

/// Seeds: one input per kind of operation and per upstream behaviour.
pub fn seeds() -> Vec<(String, Vec<u8>)> {
    let mut out = vec![];
    for (i, b) in BEHAVIOURS.iter().enumerate() {
        out.push((format!("proxy_conversation/upstream-{b:?}"), vec![0, i as u8, 0, 0]));
    }
    out.push(("proxy_conversation/pipelined".into(), vec![2, 1, 9, 0, 0]));
    out.push((
        "proxy_conversation/text-ping-garbage".into(),
        vec![3, 4, 5, 4, 0x81, 0x01, 0xa1, 0x78],
    ));
    out.push((
        "proxy_conversation/blank-prompt-reconnect".into(),
        vec![6, 0, 7, 6, 1, 0, 10, 0, 0],
    ));
    out
}
