//! The log format of `s2m2d` and `s2m2-bridge` (on stderr): colours only
//! on a terminal and without `NO_COLOR`; under journald no time stamp
//! (journald adds its own) and a syslog priority prefix (`<3>` … `<7>`)
//! that journald turns into the entry's priority.

use std::ffi::OsStr;
use std::fmt;

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::util::{SubscriberInitExt as _, TryInitError};

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogStyle {
    /// ANSI colours.
    pub ansi: bool,
    /// stderr is the journal's stream: no time stamp, priority prefixes.
    pub journald: bool,
}

impl LogStyle {
    /// The style for this process's stderr and environment.
    pub fn detect() -> LogStyle {
        use std::io::IsTerminal;
        LogStyle::decide(
            std::io::stderr().is_terminal(),
            std::env::var_os("NO_COLOR").as_deref(),
            std::env::var_os("JOURNAL_STREAM").as_deref(),
            stderr_identity(),
        )
    }

    /// The style from the facts [`LogStyle::detect`] gathers: whether stderr
    /// is a terminal, `NO_COLOR` (colours off when set and not empty, as
    /// no-color.org asks), `JOURNAL_STREAM` (`DEVICE:INODE` of the journal's
    /// stream, set by systemd) and stderr's device and inode: journald only
    /// when they are the ones systemd named, so a child whose stderr was
    /// redirected elsewhere keeps its time stamps.
    pub fn decide(
        stderr_is_terminal: bool,
        no_color: Option<&OsStr>,
        journal_stream: Option<&OsStr>,
        stderr: Option<(u64, u64)>,
    ) -> LogStyle {
        let no_color = no_color.is_some_and(|v| !v.is_empty());
        let journald = match (journal_stream.and_then(parse_journal_stream), stderr) {
            (Some(named), Some(actual)) => named == actual,
            _ => false,
        };
        LogStyle {
            ansi: stderr_is_terminal && !no_color,
            journald,
        }
    }
}

/// `JOURNAL_STREAM`'s `DEVICE:INODE`, both decimal.
fn parse_journal_stream(v: &OsStr) -> Option<(u64, u64)> {
    let (dev, ino) = v.to_str()?.split_once(':')?;
    Some((dev.parse().ok()?, ino.parse().ok()?))
}

/// Device and inode of stderr (what `JOURNAL_STREAM` names).
fn stderr_identity() -> Option<(u64, u64)> {
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let fd = std::io::stderr().as_fd().try_clone_to_owned().ok()?;
    let meta = std::fs::File::from(fd).metadata().ok()?;
    Some((meta.dev(), meta.ino()))
}

/// Installs the global subscriber: `filter`, written to stderr in `style`.
pub fn init(filter: EnvFilter, style: LogStyle) -> Result<(), TryInitError> {
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(style.ansi);
    if style.journald {
        builder
            .event_format(SyslogPriority(
                tracing_subscriber::fmt::format().without_time(),
            ))
            .finish()
            .try_init()
    } else {
        builder.finish().try_init()
    }
}

/// The syslog priority journald reads from the start of a line.
pub fn syslog_priority(level: &Level) -> u8 {
    match *level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// Writes `<priority>` before each event formatted by the inner format.
struct SyslogPriority<F>(F);

impl<S, N, F> FormatEvent<S, N> for SyslogPriority<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(writer, "<{}>", syslog_priority(event.metadata().level()))?;
        self.0.format_event(ctx, writer, event)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn os(s: &str) -> Option<&OsStr> {
        Some(OsStr::new(s))
    }

    #[test]
    fn colours_only_on_a_terminal_without_no_color() {
        let d = |tty, nc| LogStyle::decide(tty, nc, None, Some((1, 2))).ansi;
        assert!(d(true, None));
        assert!(!d(false, None));
        assert!(!d(true, os("1")));
        assert!(!d(false, os("1")));
        // An empty NO_COLOR does not count (no-color.org).
        assert!(d(true, os("")));
    }

    #[test]
    fn journald_only_when_stderr_is_the_stream_it_names() {
        let j = |stream, id| LogStyle::decide(false, None, stream, id).journald;
        assert!(j(os("64769:12345"), Some((64769, 12345))));
        assert!(!j(os("64769:12345"), Some((64769, 99))));
        assert!(!j(os("64769:12345"), None));
        assert!(!j(None, Some((64769, 12345))));
        assert!(!j(os("garbage"), Some((64769, 12345))));
        assert!(!j(os(""), Some((0, 0))));
    }

    #[test]
    fn priorities_follow_syslog() {
        assert_eq!(syslog_priority(&Level::ERROR), 3);
        assert_eq!(syslog_priority(&Level::WARN), 4);
        assert_eq!(syslog_priority(&Level::INFO), 6);
        assert_eq!(syslog_priority(&Level::DEBUG), 7);
        assert_eq!(syslog_priority(&Level::TRACE), 7);
    }
}
