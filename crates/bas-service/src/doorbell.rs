//! The doorbell a blocked server sleeps on: a futex word in POSIX shared memory named after the
//! service (`/dev/shm/bas-wake-…`), which a client rings after each request it sends.
//!
//! Why not iceoryx2's event: waking a thread blocked on it (a Unix datagram socket under a bit
//! set) after 20-200 ms of idling took 75-85 µs p50 on a 2-core AMD EPYC VM, a futex 25-30 µs
//! (`cargo bench --bench ipc -- wake_after_idle`, docs/performance.md). And a client rings with
//! a syscall only while the server says it sleeps: a spinning server costs its clients nothing.
//!
//! No lost wake-up: the server marks itself sleeping *before* it reads the ring count and checks
//! its queue one last time, and waits only while the count is still the one it read; a client
//! bumps the count *after* its request is in the queue, then reads the mark (all SeqCst). Either
//! the server's read saw the bump (and so the request), or the client's read sees the mark and
//! wakes it; FUTEX_WAIT returns at once when the count moved in between.
//!
//! The segment outlives a killed server (the next one on the service reuses it, so clients'
//! mappings stay good; any server removes the bells of dead servers when it starts, as it does
//! iceoryx2's dead nodes); a server that stops cleanly marks it closed and unlinks it, and a
//! client that finds its bell closed opens the current one on its next ring. Mode 0600: clients of the
//! server's user only (others still get answers, within the server's poll interval).

use crate::error::{Result, ServiceError};
use std::ffi::CString;
use std::ptr::NonNull;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

const PREFIX: &str = "/bas-wake-";

/// "BASW" little-endian: the segment is a bas doorbell.
const MAGIC: u32 = u32::from_le_bytes(*b"BASW");

#[repr(C)]
struct Bell {
    magic: AtomicU32,
    /// Bumped by every ring; the futex word.
    rings: AtomicU32,
    /// 1 while the server is about to sleep or sleeping.
    sleeping: AtomicU32,
    /// 1 once the server that made it stopped cleanly (the segment is unlinked).
    closed: AtomicU32,
    /// The serving process (0: not yet written).
    pid: AtomicU32,
    /// Bumped after every answer the server sends; the futex word clients wait on.
    answers: AtomicU32,
    /// Clients blocked in `await_answer` (the server wakes them only when there are any).
    waiting: AtomicU32,
}

pub struct Doorbell {
    bell: NonNull<Bell>,
    name: CString,
    /// The server's end unlinks the segment when dropped.
    owner: bool,
}

// SAFETY: the mapping is shared memory that only atomics touch; it lives until drop.
unsafe impl Send for Doorbell {}
// SAFETY: as above: every access through `&Doorbell` is atomic.
unsafe impl Sync for Doorbell {}

/// The shared-memory name of a service's doorbell: every byte that is not ASCII alphanumeric is
/// written `_xx` (hex), so that distinct service names give distinct names.
fn shm_name(service: &str) -> Result<CString> {
    let mut name = String::from(PREFIX);
    for b in service.bytes() {
        if b.is_ascii_alphanumeric() {
            name.push(b as char);
        } else {
            name.push_str(&format!("_{b:02x}"));
        }
    }
    if name.len() > 255 {
        return Err(ServiceError::Invalid(format!(
            "service name `{service}` is too long for its doorbell (shared-memory names take \
             255 bytes, this one needs {})",
            name.len()
        )));
    }
    CString::new(name).map_err(|_| ServiceError::Invalid("service name holds a NUL byte".into()))
}

fn os_error(what: String) -> ServiceError {
    ServiceError::Unavailable(format!("{what}: {}", std::io::Error::last_os_error()))
}

impl Doorbell {
    /// The server's end: creates the segment, or reuses the one a killed server left.
    pub fn create(service: &str) -> Result<Self> {
        let bell = Self::map(service, true)?;
        let b = bell.bell();
        b.sleeping.store(0, Ordering::SeqCst);
        b.closed.store(0, Ordering::SeqCst);
        b.pid.store(std::process::id(), Ordering::SeqCst);
        b.magic.store(MAGIC, Ordering::SeqCst);
        Ok(bell)
    }

    /// Unlinks the bells whose server process is gone (killed; a clean stop unlinks its own);
    /// returns how many. Bells of live servers, and segments that are not bells, stay.
    pub fn remove_dead() -> usize {
        let Ok(dir) = std::fs::read_dir("/dev/shm") else { return 0 };
        let mut removed = 0;
        for entry in dir.flatten() {
            let file = entry.file_name();
            let Some(name) = file.to_str().filter(|n| n.starts_with(&PREFIX[1..])) else {
                continue;
            };
            let Ok(c) = CString::new(format!("/{name}")) else { continue };
            let Ok(bell) = Self::map_name(c, false) else { continue };
            let b = bell.bell();
            let pid = b.pid.load(Ordering::SeqCst);
            // SAFETY: signal 0 only checks that the process exists.
            let gone = pid != 0
                && unsafe { libc::kill(pid as libc::pid_t, 0) } != 0
                && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
            if b.magic.load(Ordering::SeqCst) == MAGIC && gone {
                b.closed.store(1, Ordering::SeqCst);
                // SAFETY: unlinking a bell whose server is dead, by its own name.
                unsafe { libc::shm_unlink(bell.name.as_ptr()) };
                removed += 1;
            }
        }
        removed
    }

    /// A client's end: the bell of the server now serving `service`.
    pub fn open(service: &str) -> Result<Self> {
        let bell = Self::map(service, false)?;
        if bell.bell().magic.load(Ordering::SeqCst) != MAGIC {
            return Err(ServiceError::Unavailable(format!(
                "{:?} is not a bas doorbell (no magic number)",
                bell.name
            )));
        }
        Ok(bell)
    }

    fn map(service: &str, create: bool) -> Result<Self> {
        Self::map_name(shm_name(service)?, create)
    }

    fn map_name(name: CString, create: bool) -> Result<Self> {
        let size = std::mem::size_of::<Bell>();
        let flags = libc::O_RDWR | if create { libc::O_CREAT } else { 0 };
        // SAFETY: a valid NUL-terminated name; the descriptor is closed below on every path.
        let fd = unsafe { libc::shm_open(name.as_ptr(), flags, 0o600) };
        if fd < 0 {
            return Err(os_error(format!("opening the doorbell {name:?}")));
        }
        let close = |e: ServiceError| {
            // SAFETY: fd is the descriptor opened above, closed once.
            unsafe { libc::close(fd) };
            e
        };
        // SAFETY: fstat writes one stat struct for the open descriptor.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        if unsafe { libc::fstat(fd, &mut st) } != 0 {
            return Err(close(os_error(format!("reading the size of {name:?}"))));
        }
        let have = usize::try_from(st.st_size).unwrap_or(0);
        if have < size {
            // A new segment is zero-filled by ftruncate; a client never grows one.
            // SAFETY: ftruncate on the open descriptor.
            if !create || unsafe { libc::ftruncate(fd, size as libc::off_t) } != 0 {
                return Err(close(ServiceError::Unavailable(format!(
                    "{name:?} holds {have} bytes, a doorbell {size}"
                ))));
            }
        }
        // SAFETY: a fresh shared mapping of `size` bytes of the descriptor, checked below.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                size,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            )
        };
        let mapped = p != libc::MAP_FAILED;
        let e = (!mapped).then(|| os_error(format!("mapping {name:?}")));
        // SAFETY: the mapping keeps the memory; the descriptor is no longer needed.
        unsafe { libc::close(fd) };
        if let Some(e) = e {
            return Err(e);
        }
        let bell = NonNull::new(p.cast::<Bell>()).expect("mmap returned a non-null mapping");
        Ok(Self { bell, name, owner: create })
    }

    fn bell(&self) -> &Bell {
        // SAFETY: the mapping is `size_of::<Bell>()` bytes, page-aligned, valid until drop, and
        // only touched through atomics.
        unsafe { self.bell.as_ref() }
    }

    /// A client's ring, after its request is in the server's queue: a syscall only when the
    /// server sleeps.
    pub fn ring(&self) -> Ring {
        let b = self.bell();
        b.rings.fetch_add(1, Ordering::SeqCst);
        let woke = b.sleeping.load(Ordering::SeqCst) != 0;
        if woke {
            futex(&b.rings, libc::FUTEX_WAKE, u32::MAX >> 1, None);
        }
        Ring { closed: b.closed.load(Ordering::SeqCst) != 0, woke }
    }

    /// The server's first step before it sleeps: marks it sleeping and returns the ring count,
    /// for `sleep`. Check the queue once more after this.
    pub fn arm(&self) -> u32 {
        let b = self.bell();
        b.sleeping.store(1, Ordering::SeqCst);
        b.rings.load(Ordering::SeqCst)
    }

    /// Sleeps until a ring after `armed` (the count `arm` returned) or `timeout`; returns whether
    /// a ring came. The server is marked awake again either way.
    pub fn sleep(&self, armed: u32, timeout: Duration) -> bool {
        let b = self.bell();
        if b.rings.load(Ordering::SeqCst) == armed {
            futex(&b.rings, libc::FUTEX_WAIT, armed, Some(timeout));
        }
        b.sleeping.store(0, Ordering::SeqCst);
        b.rings.load(Ordering::SeqCst) != armed
    }

    /// Marks the server awake without sleeping (the last check found work).
    pub fn disarm(&self) {
        self.bell().sleeping.store(0, Ordering::SeqCst);
    }

    /// The server's step after it sent answers: wakes the clients waiting for one (a syscall
    /// only when some wait).
    pub fn answered(&self) {
        let b = self.bell();
        b.answers.fetch_add(1, Ordering::SeqCst);
        if b.waiting.load(Ordering::SeqCst) != 0 {
            futex(&b.answers, libc::FUTEX_WAKE, u32::MAX >> 1, None);
        }
    }

    /// A client's wait for its answer after its ring woke the server: blocks until the server
    /// sends an answer (to any client) or `timeout`, unless `ready` says it is there. Blocking,
    /// not spinning: the woken server may run on this client's core. No lost wake-up, as for
    /// `ring`: the client counts itself waiting before it reads the answer count and looks once
    /// more; the server bumps the count after its answer is out, then reads the waiters.
    pub fn await_answer(&self, ready: impl FnOnce() -> bool, timeout: Duration) {
        let b = self.bell();
        b.waiting.fetch_add(1, Ordering::SeqCst);
        let seen = b.answers.load(Ordering::SeqCst);
        if !ready() {
            futex(&b.answers, libc::FUTEX_WAIT, seen, Some(timeout));
        }
        b.waiting.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Drop for Doorbell {
    fn drop(&mut self) {
        if self.owner {
            self.bell().closed.store(1, Ordering::SeqCst);
            // SAFETY: unlinking by the name this end created.
            unsafe { libc::shm_unlink(self.name.as_ptr()) };
        }
        // SAFETY: unmapping the mapping made in `map`, once; nothing refers to it after drop.
        unsafe { libc::munmap(self.bell.as_ptr().cast(), std::mem::size_of::<Bell>()) };
    }
}

/// What a ring found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ring {
    /// This bell's server has stopped: open the current one.
    pub closed: bool,
    /// The server was asleep and this ring woke it: it may run on the ringing client's core.
    pub woke: bool,
}

/// FUTEX_WAIT (while `*word == val`, at most `timeout`) or FUTEX_WAKE (up to `val` waiters) on a
/// word other processes map too (the shared, not the process-private, futex).
fn futex(word: &AtomicU32, op: libc::c_int, val: u32, timeout: Option<Duration>) {
    let ts = timeout.map(|t| libc::timespec {
        tv_sec: libc::time_t::try_from(t.as_secs()).unwrap_or(libc::time_t::MAX),
        tv_nsec: libc::c_long::from(t.subsec_nanos()),
    });
    let tsp = ts.as_ref().map_or(std::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: the futex syscall reads the aligned u32 behind a valid reference and, for WAIT, a
    // valid timespec or null. EINTR, EAGAIN and ETIMEDOUT all mean "look again", so the result
    // is not needed.
    unsafe { libc::syscall(libc::SYS_futex, word.as_ptr(), op, val, tsp) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    fn unique(what: &str) -> String {
        format!("bas/test-bell-{what}-{}", std::process::id())
    }

    #[test]
    fn an_answer_wakes_a_waiting_client_and_one_already_there_is_not_waited_for() {
        let name = unique("answer");
        let server = Doorbell::create(&name).unwrap();
        let client = Doorbell::open(&name).unwrap();
        // Nothing answered: the wait runs to its timeout.
        let t = Instant::now();
        client.await_answer(|| false, Duration::from_millis(30));
        assert!(t.elapsed() >= Duration::from_millis(25));
        // An answer from another process's thread ends a 10 s wait.
        let t = Instant::now();
        let answerer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            server.answered();
            server
        });
        client.await_answer(|| false, Duration::from_secs(10));
        assert!(t.elapsed() < Duration::from_secs(5), "woken by the answer, not the timeout");
        let _server = answerer.join().unwrap();
        // An answer already there is not waited for.
        let t = Instant::now();
        client.await_answer(|| true, Duration::from_secs(10));
        assert!(t.elapsed() < Duration::from_secs(1));
    }

    #[test]
    fn a_ring_wakes_a_sleeping_server_and_a_quiet_bell_times_out() {
        let name = unique("wake");
        let server = Doorbell::create(&name).unwrap();
        let client = Doorbell::open(&name).unwrap();
        // Nobody rings: the sleep runs to its timeout and says so.
        let armed = server.arm();
        let t = Instant::now();
        assert!(!server.sleep(armed, Duration::from_millis(30)));
        assert!(t.elapsed() >= Duration::from_millis(25));
        // A ring from another thread ends a 10 s sleep.
        let t = Instant::now();
        let armed = server.arm();
        let ringer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            client.ring()
        });
        assert!(server.sleep(armed, Duration::from_secs(10)));
        assert!(t.elapsed() < Duration::from_secs(5), "woken by the ring, not the timeout");
        let rang = ringer.join().unwrap();
        assert!(!rang.closed, "the server is still there");
        assert!(rang.woke, "the ring found the server asleep and woke it");
        // A ring between `arm` and `sleep` (the request came during the last check) is not lost.
        let client = Doorbell::open(&name).unwrap();
        let armed = server.arm();
        client.ring();
        let t = Instant::now();
        assert!(server.sleep(armed, Duration::from_secs(10)));
        assert!(t.elapsed() < Duration::from_secs(5));
    }

    #[test]
    fn a_stopped_server_says_so_and_its_successor_is_found() {
        let name = unique("restart");
        let first = Doorbell::create(&name).unwrap();
        let client = Doorbell::open(&name).unwrap();
        assert!(!client.ring().closed);
        drop(first);
        assert!(client.ring().closed, "the bell of a server that stopped says it is closed");
        assert!(Doorbell::open(&name).is_err(), "a stopped server's bell is gone");
        let _second = Doorbell::create(&name).unwrap();
        assert!(!Doorbell::open(&name).unwrap().ring().closed);
    }

    #[test]
    fn the_bells_of_dead_servers_are_removed_and_live_ones_kept() {
        let (dead, live) = (unique("dead"), unique("live"));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        child.wait().unwrap();
        let gone = Doorbell::create(&dead).unwrap();
        gone.bell().pid.store(child.id(), Ordering::SeqCst); // as if that process had served
        std::mem::forget(gone); // killed: nothing unlinked
        let _live = Doorbell::create(&live).unwrap();
        assert!(Doorbell::remove_dead() >= 1);
        assert!(Doorbell::open(&dead).is_err(), "the dead server's bell is gone");
        assert!(Doorbell::open(&live).is_ok(), "a live server's bell stays");
    }

    #[test]
    fn names_are_distinct_and_bad_segments_are_refused() {
        assert_ne!(shm_name("a/b").unwrap(), shm_name("a_b").unwrap());
        assert_eq!(
            shm_name("bas/calibrate").unwrap().to_str().unwrap(),
            "/bas-wake-bas_2fcalibrate"
        );
        assert!(shm_name(&"x".repeat(300)).is_err());
        let e = Doorbell::open(&unique("missing")).err().unwrap().to_string();
        assert!(e.contains("opening the doorbell"), "{e}");
        // A segment that is not a doorbell (too small) is refused by name.
        let name = unique("foreign");
        let c = shm_name(&name).unwrap();
        // SAFETY: creating and closing an empty segment for the test.
        unsafe {
            let fd = libc::shm_open(c.as_ptr(), libc::O_RDWR | libc::O_CREAT, 0o600);
            assert!(fd >= 0);
            libc::close(fd);
        }
        let e = Doorbell::open(&name).err().unwrap().to_string();
        let want = format!("holds 0 bytes, a doorbell {}", std::mem::size_of::<Bell>());
        assert!(e.contains(&want), "{e}");
        // SAFETY: removing the test's segment.
        unsafe { libc::shm_unlink(c.as_ptr()) };
    }
}
