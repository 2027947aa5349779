//! `bas serve` processes started by another command (a campaign's servers, one per checkpoint;
//! the latency benchmark's): started from the `bas` executable, stopped with SIGTERM (the server
//! drains what is queued and exits) and waited for when dropped.

use std::ffi::OsStr;
use std::path::Path;
use std::process::{Child, Command, Stdio};

#[derive(Default)]
pub struct Servers {
    children: Vec<Child>,
}

impl Servers {
    /// Starts `exe serve --service SERVICE` with `checkpoint` (the embedded default if None) and
    /// `extra` arguments, returning its pid. The caller connects a `Client`, which waits for the
    /// server to come up.
    pub fn spawn(
        &mut self,
        exe: &Path,
        service: &str,
        checkpoint: Option<&Path>,
        extra: &[&OsStr],
    ) -> std::io::Result<u32> {
        let mut cmd = Command::new(exe);
        cmd.args(["serve", "--service", service]);
        if let Some(c) = checkpoint {
            cmd.arg("--checkpoint").arg(c);
        }
        let child = cmd.args(extra).stdout(Stdio::null()).stderr(Stdio::null()).spawn()?;
        let pid = child.id();
        self.children.push(child);
        Ok(pid)
    }
}

impl Drop for Servers {
    fn drop(&mut self) {
        for c in &self.children {
            // SAFETY: kill(2) with a valid signal on the pid of our own child, which has not been
            // waited for yet, so the pid cannot have been reused.
            unsafe {
                libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        for c in &mut self.children {
            let _ = c.wait();
        }
    }
}

/// CPU seconds (user + system) process `pid` has used so far, from `/proc/PID/stat`.
pub fn cpu_seconds(pid: u32) -> std::io::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    let bad =
        || std::io::Error::new(std::io::ErrorKind::InvalidData, "unexpected /proc stat format");
    let after = stat.rsplit_once(')').map(|(_, r)| r).ok_or_else(bad)?;
    let f: Vec<&str> = after.split_whitespace().collect();
    let field = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).ok_or_else(bad);
    // utime and stime, fields 14 and 15 of stat(5), counted from after the command name.
    let ticks = field(11)? + field(12)?;
    // SAFETY: sysconf reads a configuration value; it has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    Ok(ticks / if hz > 0 { hz as f64 } else { 100.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropping_stops_the_children_with_sigterm() {
        // `sleep` stands in for a server here: what is tested is the signal and the wait.
        let mut s = Servers::default();
        let child = Command::new("sleep").arg("30").spawn().unwrap();
        let pid = child.id();
        s.children.push(child);
        let t = std::time::Instant::now();
        drop(s);
        assert!(t.elapsed() < std::time::Duration::from_secs(5));
        // The process is gone (reaped): signalling it now fails.
        assert_eq!(unsafe { libc::kill(pid as libc::pid_t, 0) }, -1);
    }

    #[test]
    fn cpu_seconds_grow_with_work_and_a_missing_process_is_an_error() {
        let me = std::process::id();
        let before = cpu_seconds(me).unwrap();
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(300) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        assert!(cpu_seconds(me).unwrap() > before + 0.1);
        assert!(cpu_seconds(u32::MAX).is_err());
    }
}
