//! The campaign's `bas serve` processes: one per checkpoint, started from the `bas` executable,
//! stopped with SIGTERM (the server drains what is queued and exits) and waited for when dropped.

use std::path::Path;
use std::process::{Child, Command, Stdio};

#[derive(Default)]
pub struct Servers {
    children: Vec<Child>,
}

impl Servers {
    /// Starts `exe serve` for `checkpoint` on `service` (with a `--config` file if given). The
    /// caller connects a `bas_service::Client`, which waits for the server to come up.
    pub fn spawn(
        &mut self,
        exe: &Path,
        checkpoint: &Path,
        service: &str,
        config: Option<&Path>,
    ) -> std::io::Result<()> {
        let mut cmd = Command::new(exe);
        cmd.arg("serve");
        if let Some(c) = config {
            cmd.arg("--config").arg(c);
        }
        let child = cmd
            .arg("--checkpoint")
            .arg(checkpoint)
            .args(["--service", service, "--max-clients", "16"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?;
        self.children.push(child);
        Ok(())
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
}
