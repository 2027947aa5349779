//! Transports behind one trait. `VirtualBus` is a CAN bus in shared memory (iceoryx2
//! publish/subscribe): every endpoint with the same name, in this process or another, sees every
//! frame the others send, with a receive timestamp; faults (error frames, bus-off) can be
//! injected and are surfaced as errors until `restart`. `SocketCanBus` is a raw SocketCAN socket
//! on a real interface (can0), with kernel receive timestamps, error frames and bus-off restart.

use crate::frame::CanFrame;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BusError {
    #[error("bus-off: the controller left the bus; restart the interface")]
    BusOff,
    #[error("CAN error frame: {0}")]
    ErrorFrame(String),
    #[error("bus {name}: {message}")]
    Io { name: String, message: String },
    #[error("bus `{spec}`: unknown kind `{kind}`, expected socketcan:IFACE or virtual:NAME")]
    UnknownKind { spec: String, kind: String },
    #[error("bus `{0}`: faults can only be injected on a virtual bus")]
    NotVirtual(String),
}

/// A received frame and when it arrived.
#[derive(Clone, Copy, Debug)]
pub struct Received {
    pub frame: CanFrame,
    pub at: Instant,
}

pub trait CanBus: Send {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// The next frame, waiting at most `timeout`; `Ok(None)` when none came.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, BusError>;
    /// Re-opens the interface after bus-off or errors.
    fn restart(&mut self) -> Result<(), BusError>;
    fn name(&self) -> &str;
}

/// The bus a `bas piper` command talks on (its --bus flag).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct BusOptions {
    /// socketcan:IFACE (a real arm, e.g. socketcan:can0) or virtual:NAME (a bare NAME is virtual).
    #[cfg_attr(feature = "cli", arg(long, default_value = "virtual:piper0"))]
    pub bus: String,
}

impl BusOptions {
    pub fn open(&self) -> Result<Box<dyn CanBus>, BusError> {
        open(&self.bus)
    }
}

/// Opens a bus named as on the command line: `socketcan:IFACE` (a real arm), `virtual:NAME`, or
/// a bare NAME (virtual).
pub fn open(spec: &str) -> Result<Box<dyn CanBus>, BusError> {
    Ok(match spec.split_once(':') {
        #[cfg(target_os = "linux")]
        Some(("socketcan", iface)) => Box::new(SocketCanBus::open(iface)?),
        Some(("virtual", name)) => Box::new(VirtualBus::open(name)?),
        Some((kind, _)) => {
            return Err(BusError::UnknownKind { spec: spec.into(), kind: kind.into() });
        }
        None => Box::new(VirtualBus::open(spec)?),
    })
}

/// The virtual bus `spec` names (`virtual:NAME` or a bare NAME), to inject faults on.
pub fn open_virtual(spec: &str) -> Result<VirtualBus, BusError> {
    let name = spec.strip_prefix("virtual:").unwrap_or(spec);
    if name.contains(':') {
        return Err(BusError::NotVirtual(spec.into()));
    }
    VirtualBus::open(name)
}

type Svc = ipc_threadsafe::Service;

#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("bas_VirtualCanFrame_v1")]
#[repr(C)]
struct WireFrame {
    sender: u64,
    /// 0 data frame, 1 bus-off, 2 error frame.
    kind: u32,
    id: u32,
    len: u32,
    data: [u8; 8],
}

pub struct VirtualBus {
    name: String,
    me: u64,
    _node: Node<Svc>,
    publisher: Publisher<Svc, WireFrame, ()>,
    subscriber: Subscriber<Svc, WireFrame, ()>,
    bus_off: bool,
}

impl VirtualBus {
    pub fn open(name: &str) -> Result<Self, BusError> {
        let io = |m: String| BusError::Io { name: name.into(), message: m };
        set_log_level(LogLevel::Error);
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| io(format!("node: {e:?}")))?;
        let sname = ServiceName::new(&format!("bas/vcan/{name}"))
            .map_err(|e| io(format!("name: {e:?}")))?;
        let svc = node
            .service_builder(&sname)
            .publish_subscribe::<WireFrame>()
            .max_publishers(16)
            .max_subscribers(16)
            .subscriber_max_buffer_size(1024)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| io(format!("service: {e:?}")))?;
        let publisher =
            svc.publisher_builder().create().map_err(|e| io(format!("publisher: {e:?}")))?;
        let subscriber =
            svc.subscriber_builder().create().map_err(|e| io(format!("subscriber: {e:?}")))?;
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let me = (u64::from(std::process::id()) << 32)
            | COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(Self { name: name.into(), me, _node: node, publisher, subscriber, bus_off: false })
    }

    fn publish(&self, kind: u32, frame: &CanFrame) -> Result<(), BusError> {
        let w = WireFrame {
            sender: self.me,
            kind,
            id: u32::from(frame.id),
            len: u32::from(frame.len),
            data: frame.data,
        };
        self.publisher
            .send_copy(w)
            .map(|_| ())
            .map_err(|e| BusError::Io { name: self.name.clone(), message: format!("send: {e:?}") })
    }

    /// Fault injection: every other endpoint on the bus goes bus-off until it restarts.
    pub fn inject_bus_off(&self) -> Result<(), BusError> {
        self.publish(1, &CanFrame::new(0, [0; 8]))
    }

    /// Fault injection: the others receive one error frame.
    pub fn inject_error_frame(&self) -> Result<(), BusError> {
        self.publish(2, &CanFrame::new(0, [0; 8]))
    }
}

impl CanBus for VirtualBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        if self.bus_off {
            return Err(BusError::BusOff);
        }
        self.publish(0, frame)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.bus_off {
                return Err(BusError::BusOff);
            }
            match self.subscriber.receive() {
                Ok(Some(s)) => {
                    let w = *s;
                    if w.sender == self.me {
                        continue;
                    }
                    match w.kind {
                        0 => {
                            return Ok(Some(Received {
                                frame: CanFrame {
                                    id: w.id as u16,
                                    len: w.len.min(8) as u8,
                                    data: w.data,
                                },
                                at: Instant::now(),
                            }));
                        }
                        1 => {
                            self.bus_off = true;
                            return Err(BusError::BusOff);
                        }
                        _ => return Err(BusError::ErrorFrame("injected error frame".into())),
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    return Err(BusError::Io {
                        name: self.name.clone(),
                        message: format!("receive: {e:?}"),
                    });
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            std::thread::sleep((deadline - now).min(Duration::from_micros(50)));
        }
    }

    fn restart(&mut self) -> Result<(), BusError> {
        // Frames queued while off are stale: drop them, as a restarted interface would.
        while let Ok(Some(_)) = self.subscriber.receive() {}
        self.bus_off = false;
        Ok(())
    }

    fn name(&self) -> &str {
        &self.name
    }
}

/// What a `LossyBus` loses of the frames it receives, changeable while the bus is in use (from
/// another thread, through the `Arc`): a share of all frames at random, every frame of one id,
/// or everything. Fault injection for tests and drills, on any bus.
#[derive(Debug, Default)]
pub struct RxLoss {
    /// Frames lost at random, per thousand (0 ..= 1000).
    pub per_mille: std::sync::atomic::AtomicU32,
    /// Every frame of this id is lost (0: none).
    pub id: std::sync::atomic::AtomicU32,
    /// Every frame is lost.
    pub all: std::sync::atomic::AtomicBool,
    /// Frames lost so far.
    pub lost: std::sync::atomic::AtomicU64,
}

/// A bus whose received frames are lost as its `RxLoss` says (sending is untouched).
pub struct LossyBus {
    inner: Box<dyn CanBus>,
    loss: std::sync::Arc<RxLoss>,
    /// xorshift64 state: a seeded, repeatable loss pattern.
    rng: u64,
}

impl LossyBus {
    pub fn new(inner: Box<dyn CanBus>, loss: std::sync::Arc<RxLoss>, seed: u64) -> Self {
        Self { inner, loss, rng: seed | 1 }
    }

    fn lose(&mut self, f: &CanFrame) -> bool {
        use std::sync::atomic::Ordering::Relaxed;
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        let lost = self.loss.all.load(Relaxed)
            || self.loss.id.load(Relaxed) == u32::from(f.id)
            || self.rng % 1000 < u64::from(self.loss.per_mille.load(Relaxed));
        if lost {
            self.loss.lost.fetch_add(1, Relaxed);
        }
        lost
    }
}

impl CanBus for LossyBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.inner.send(frame)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.inner.recv_timeout(left)? {
                // Lost: wait for the next one within what is left of the timeout.
                Some(r) if self.lose(&r.frame) => continue,
                other => return Ok(other),
            }
        }
    }

    fn restart(&mut self) -> Result<(), BusError> {
        self.inner.restart()
    }

    fn name(&self) -> &str {
        self.inner.name()
    }
}

/// A real CAN interface through SocketCAN (Linux). Error frames are received (the error filter
/// accepts all classes); bus-off is reported as `BusError::BusOff` until `restart`, which asks
/// the kernel to restart the controller (needs CAP_NET_ADMIN, or `restart-ms` set on the
/// interface: `ip link set can0 type can bitrate 1000000 restart-ms 100`) and reopens the socket.
#[cfg(target_os = "linux")]
pub struct SocketCanBus {
    iface: String,
    socket: socketcan::CanSocket,
    bus_off: bool,
}

#[cfg(target_os = "linux")]
impl SocketCanBus {
    pub fn open(iface: &str) -> Result<Self, BusError> {
        Ok(Self { iface: iface.into(), socket: Self::socket(iface)?, bus_off: false })
    }

    fn socket(iface: &str) -> Result<socketcan::CanSocket, BusError> {
        use socketcan::{Socket, SocketOptions};
        let io = |what: &str, e: std::io::Error| BusError::Io {
            name: iface.into(),
            message: format!(
                "{what}: {e} (is the interface up? `ip link set {iface} up type can bitrate 1000000`)"
            ),
        };
        let s = socketcan::CanSocket::open(iface)
            .map_err(|e| io("opening the SocketCAN interface", e))?;
        s.set_error_filter_accept_all().map_err(|e| io("error filter", e))?;
        s.set_recv_timestamp(true).map_err(|e| io("receive timestamps", e))?;
        s.set_nonblocking(true).map_err(|e| io("non-blocking mode", e))?;
        Ok(s)
    }

    fn io(&self, what: &str, e: impl std::fmt::Display) -> BusError {
        BusError::Io { name: self.iface.clone(), message: format!("{what}: {e}") }
    }

    fn convert(
        &mut self,
        f: socketcan::CanFrame,
        at: Instant,
    ) -> Result<Option<Received>, BusError> {
        use socketcan::{EmbeddedFrame, Frame};
        match f {
            socketcan::CanFrame::Data(d) => {
                if d.is_extended() {
                    return Ok(None); // the PiPER speaks 11-bit ids only
                }
                let mut data = [0u8; 8];
                data[..d.data().len()].copy_from_slice(d.data());
                Ok(Some(Received {
                    frame: CanFrame { id: d.raw_id() as u16, len: d.dlc() as u8, data },
                    at,
                }))
            }
            socketcan::CanFrame::Remote(_) => Ok(None),
            socketcan::CanFrame::Error(e) => {
                let err = e.into_error();
                if err.is_bus_off() {
                    self.bus_off = true;
                    Err(BusError::BusOff)
                } else {
                    Err(BusError::ErrorFrame(err.to_string()))
                }
            }
        }
    }
}

#[cfg(target_os = "linux")]
impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        if self.bus_off {
            return Err(BusError::BusOff);
        }
        let id = StandardId::new(frame.id)
            .ok_or_else(|| self.io("send", format!("id {:#x} is not an 11-bit id", frame.id)))?;
        let f = socketcan::CanFrame::new(id, &frame.data[..usize::from(frame.len.min(8))])
            .ok_or_else(|| self.io("send", "more than 8 data bytes"))?;
        // A full transmit queue (ENOBUFS/EAGAIN) is an error for this frame; the next cycle sends anew.
        self.socket.write_frame(&f).map_err(|e| self.io("send", e))
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, BusError> {
        use socketcan::Socket;
        if self.bus_off {
            return Err(BusError::BusOff);
        }
        let deadline = Instant::now() + timeout;
        loop {
            // Frames already queued carry the kernel's arrival time.
            match self.socket.read_frame_with_timestamp() {
                Ok((f, ts)) => {
                    let age = std::time::SystemTime::now().duration_since(ts).unwrap_or_default();
                    let at = Instant::now().checked_sub(age).unwrap_or_else(Instant::now);
                    match self.convert(f, at)? {
                        Some(r) => return Ok(Some(r)),
                        None => continue,
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(self.io("receive", e)),
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Wait for the next frame; it arrives now, so now is its time.
            match self.socket.read_frame_timeout(deadline - now) {
                Ok(f) => match self.convert(f, Instant::now())? {
                    Some(r) => return Ok(Some(r)),
                    None => continue,
                },
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                    ) =>
                {
                    return Ok(None);
                }
                Err(e) => return Err(self.io("receive", e)),
            }
        }
    }

    fn restart(&mut self) -> Result<(), BusError> {
        if self.bus_off {
            match socketcan::CanInterface::open(&self.iface).and_then(|i| i.restart()) {
                Ok(()) => tracing::info!("{}: controller restarted after bus-off", self.iface),
                Err(e) => tracing::warn!(
                    "{}: cannot restart the controller ({e}); relying on the interface's restart-ms",
                    self.iface
                ),
            }
        }
        self.socket = Self::socket(&self.iface)?;
        self.bus_off = false;
        Ok(())
    }

    fn name(&self) -> &str {
        &self.iface
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_see_each_others_frames_not_their_own() {
        let name = format!("unit-{}", std::process::id());
        let mut a = VirtualBus::open(&name).unwrap();
        let mut b = VirtualBus::open(&name).unwrap();
        let f = CanFrame::new(0x155, [1, 2, 3, 4, 5, 6, 7, 8]);
        a.send(&f).unwrap();
        assert_eq!(b.recv_timeout(Duration::from_millis(100)).unwrap().unwrap().frame, f);
        assert!(
            a.recv_timeout(Duration::from_millis(10)).unwrap().is_none(),
            "own frames are not echoed"
        );
        a.inject_bus_off().unwrap();
        assert_eq!(b.recv_timeout(Duration::from_millis(100)).unwrap_err(), BusError::BusOff);
        assert_eq!(b.send(&f).unwrap_err(), BusError::BusOff);
        b.restart().unwrap();
        a.send(&f).unwrap();
        assert_eq!(b.recv_timeout(Duration::from_millis(100)).unwrap().unwrap().frame, f);
        a.inject_error_frame().unwrap();
        assert!(matches!(b.recv_timeout(Duration::from_millis(100)), Err(BusError::ErrorFrame(_))));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn socketcan_names_a_missing_interface() {
        // No CAN hardware (and no vcan module) here: opening must fail clearly, naming the interface.
        let e = SocketCanBus::open("bascan9").err().expect("no such interface");
        let s = e.to_string();
        assert!(s.contains("bascan9") && s.contains("ip link set"), "{s}");
    }
}
