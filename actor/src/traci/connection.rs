//! One TCP connection to SUMO that sends and receives whole messages: an `i32` total length
//! (counting its own 4 bytes) followed by one or more commands.

use super::TraciError;
use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// Replies larger than this are refused as malformed rather than allocated.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

pub struct Connection {
    stream: TcpStream,
    timeout: Duration,
    /// The last reply, reused between messages.
    inbox: Vec<u8>,
    outbox: Vec<u8>,
}

impl Connection {
    pub fn new(stream: TcpStream, timeout: Duration) -> Result<Self, TraciError> {
        stream.set_nodelay(true).map_err(TraciError::Io)?;
        stream.set_read_timeout(Some(timeout)).map_err(TraciError::Io)?;
        stream.set_write_timeout(Some(timeout)).map_err(TraciError::Io)?;
        Ok(Self { stream, timeout, inbox: Vec::with_capacity(1 << 16), outbox: Vec::with_capacity(1 << 12) })
    }

    /// Sends `commands` (already encoded, back to back) as one message and returns the reply body.
    pub fn exchange(&mut self, commands: &[u8]) -> Result<&[u8], TraciError> {
        self.outbox.clear();
        self.outbox.extend_from_slice(&(commands.len() as i32 + 4).to_be_bytes());
        self.outbox.extend_from_slice(commands);
        self.stream.write_all(&self.outbox).map_err(|e| self.io_error(e))?;
        let mut header = [0u8; 4];
        self.stream.read_exact(&mut header).map_err(|e| self.io_error(e))?;
        let total = i32::from_be_bytes(header);
        if total < 4 || total as usize > MAX_MESSAGE_BYTES {
            return Err(super::DecodeError::BadLength { at: 0, value: total as i64 }.into());
        }
        self.inbox.resize(total as usize - 4, 0);
        self.stream.read_exact(&mut self.inbox).map_err(|e| self.io_error(e))?;
        Ok(&self.inbox)
    }

    fn io_error(&self, e: std::io::Error) -> TraciError {
        match e.kind() {
            ErrorKind::WouldBlock | ErrorKind::TimedOut => TraciError::Timeout { seconds: self.timeout.as_secs_f64() },
            ErrorKind::UnexpectedEof
            | ErrorKind::ConnectionReset
            | ErrorKind::BrokenPipe
            | ErrorKind::ConnectionAborted => TraciError::Closed { status: String::new() },
            _ => TraciError::Io(e),
        }
    }
}
