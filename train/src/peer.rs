//! Data parallelism across two training processes on one machine: each computes the gradients
//! of its share of a step's chunks, and the two exchange them (per parameter, f32 vectors over
//! a Unix socket) so that both apply the same mean gradient and hold the same weights.
//!
//! Why processes and not threads: burn-autodiff holds one global lock through each backward
//! pass, so a second training thread in one process gains ~15 % where a second process uses
//! the second core (docs/training.md). The leader (rank 0) does everything a run writes (CSV,
//! checkpoints, validation, the weights); the follower (rank 1) only computes and exchanges.
//!
//! Sums run leader first on both sides (`a + b`, a the leader's), and each process's share of
//! a step is a contiguous part of the step's chunk list, so with one chunk per process a
//! two-process run with `workers` 2 gives the bits of a one-process run with `workers` 2.

use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// One end of the exchange.
pub struct Peer {
    /// 0: the leader, 1: the follower.
    pub rank: usize,
    stream: UnixStream,
    path: PathBuf,
}

/// How long either side waits for the other to start.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(300);

impl Peer {
    /// The leader binds `path` (a stale socket file from an earlier run is replaced) and waits
    /// for the follower; the follower connects to it, retrying while the leader starts.
    pub fn connect(path: &Path, rank: usize) -> Result<Peer> {
        let t0 = Instant::now();
        let stream = match rank {
            0 => {
                if path.exists() {
                    std::fs::remove_file(path)
                        .with_context(|| format!("removing the stale socket {}", path.display()))?;
                }
                let l = UnixListener::bind(path)
                    .with_context(|| format!("binding the peer socket {}", path.display()))?;
                l.set_nonblocking(true)?;
                loop {
                    match l.accept() {
                        Ok((s, _)) => break s,
                        Err(e) if e.kind() == ErrorKind::WouldBlock => {
                            if t0.elapsed() > CONNECT_TIMEOUT {
                                bail!(
                                    "no follower (--rank 1) connected to {} within {} s",
                                    path.display(),
                                    CONNECT_TIMEOUT.as_secs()
                                );
                            }
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        Err(e) => {
                            return Err(e)
                                .with_context(|| format!("accepting on {}", path.display()));
                        }
                    }
                }
            }
            1 => loop {
                match UnixStream::connect(path) {
                    Ok(s) => break s,
                    Err(e) => {
                        if t0.elapsed() > CONNECT_TIMEOUT {
                            return Err(e).with_context(|| {
                                format!(
                                    "no leader (--rank 0) listening on {} within {} s",
                                    path.display(),
                                    CONNECT_TIMEOUT.as_secs()
                                )
                            });
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                }
            },
            r => bail!("--rank {r}: expected 0 (leader) or 1 (follower)"),
        };
        stream.set_nonblocking(false)?;
        Ok(Peer {
            rank,
            stream,
            path: path.to_path_buf(),
        })
    }

    fn send(&mut self, v: Option<&[f32]>) -> Result<()> {
        let n = v.map_or(0u64, |v| v.len() as u64 + 1);
        let mut buf = Vec::with_capacity(8 + 4 * v.map_or(0, |v| v.len()));
        buf.extend_from_slice(&n.to_le_bytes());
        for x in v.unwrap_or(&[]) {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        self.stream
            .write_all(&buf)
            .with_context(|| format!("sending to the peer on {}", self.path.display()))
    }

    /// `Ok(None)` when the other side closed the connection before a message began.
    fn recv(&mut self) -> Result<Option<Option<Vec<f32>>>> {
        let mut head = [0u8; 8];
        match self.stream.read_exact(&mut head) {
            Ok(()) => {}
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => return Ok(None),
            Err(e) => {
                return Err(e).with_context(|| {
                    format!("receiving from the peer on {}", self.path.display())
                });
            }
        }
        let n = u64::from_le_bytes(head);
        if n == 0 {
            return Ok(Some(None));
        }
        let len = usize::try_from(n - 1).context("peer message length")?;
        if len > 1 << 28 {
            bail!(
                "the peer on {} sent a vector of {len} floats",
                self.path.display()
            );
        }
        let mut b = vec![0u8; 4 * len];
        self.stream
            .read_exact(&mut b)
            .with_context(|| format!("the peer on {} closed mid-message", self.path.display()))?;
        Ok(Some(Some(
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )))
    }

    /// Swaps one vector (or its absence) with the other side: the leader sends first, so
    /// neither blocks on a full socket buffer. Returns the other side's; `Ok(None)` when it
    /// has closed the connection (the leader ended the run).
    pub fn exchange(&mut self, mine: Option<&[f32]>) -> Result<Option<Option<Vec<f32>>>> {
        if self.rank == 0 {
            self.send(mine)?;
            self.recv()
        } else {
            let theirs = self.recv()?;
            if theirs.is_some() {
                self.send(mine)?;
            }
            Ok(theirs)
        }
    }

    /// The leader-first sum of this side's vector and the other side's: `a + b` with `a` the
    /// leader's on both sides, so both get the same bits. A side without the vector adds
    /// nothing.
    pub fn combine(
        &self,
        mine: Option<Vec<f32>>,
        theirs: Option<Vec<f32>>,
    ) -> Result<Option<Vec<f32>>> {
        let (a, b) = if self.rank == 0 {
            (mine, theirs)
        } else {
            (theirs, mine)
        };
        Ok(match (a, b) {
            (Some(mut a), Some(b)) => {
                if a.len() != b.len() {
                    bail!(
                        "the peers' gradients differ in length ({} vs {})",
                        a.len(),
                        b.len()
                    );
                }
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                Some(a)
            }
            (a, b) => a.or(b),
        })
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if self.rank == 0 {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}
