//! The `autoscaler` command line: `extract`, `match`, `flow`, `eval` and `info`.
//!
//! Results go to files (written atomically) and a short summary to stdout; progress bars and
//! warnings go to stderr (bars only when stderr is a terminal). Every failure is one line on
//! stderr and exit status 1 (usage errors: clap's status 2); no output file is left half
//! written, and `match` writes nothing when no match survives.

pub mod backend;
pub mod embedded;
pub mod eval;
pub mod extract;
pub mod flow;
pub mod info;
pub mod input;
pub mod matching;
pub mod memory;

use std::fmt;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

use clap::{Args, Parser, Subcommand};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use backend::Backend;
pub use eval::EvalArgs;
pub use extract::ExtractArgs;
pub use flow::FlowArgs;
pub use info::InfoArgs;
pub use matching::{MatchArgs, SearchArgs, VizStyle};

/// A failure of a subcommand, as the one line printed to stderr.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CliError(pub String);

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CliError {}

impl CliError {
    /// The message as one line: line breaks inside it (some decoders' messages end in one)
    /// become `; `, and leading or trailing white space goes.
    pub fn one_line(self) -> CliError {
        if !self.0.contains(['\n', '\r']) && self.0.trim() == self.0 {
            return self;
        }
        let parts: Vec<&str> = self
            .0
            .split(['\n', '\r'])
            .map(str::trim)
            .filter(|part| !part.is_empty())
            .collect();
        CliError(parts.join("; "))
    }
}

/// Dense AutoScaler descriptors, sparse matches, evaluation and pictures.
#[derive(Debug, Parser)]
#[command(
    name = "autoscaler",
    version,
    about = "Dense AutoScaler descriptors (int8 engine or f32 reference), sparse matches, dense flow, evaluation and pictures",
    long_about = None
)]
pub struct Cli {
    /// The subcommand.
    #[command(subcommand)]
    pub command: Command,
    /// No progress bars, warnings or summaries (errors are still printed).
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// Progress (with an ETA) on stderr even when it is not a terminal: a line every 5 s.
    #[arg(long, global = true, conflicts_with = "quiet")]
    pub progress: bool,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Dense descriptor map of one picture as .npy (H, W, C), int8 or float32.
    Extract(ExtractArgs),
    /// Sparse correspondences from picture A to picture B.
    Match(MatchArgs),
    /// Dense flow from A to B: the matches interpolated along A's edges (EpicFlow-style).
    Flow(FlowArgs),
    /// Scores predicted matches or flow against ground truth.
    Eval(EvalArgs),
    /// A quantized model's parameters, flash bytes, MACs per pixel and scratch.
    Info(InfoArgs),
}

/// Which model computes descriptors.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Quantized model blob (.asq) for the int8 engine [default: the embedded model].
    #[arg(long, value_name = "BLOB", conflicts_with = "float")]
    pub model: Option<PathBuf>,
    /// Use the f32 reference instead of the int8 engine.
    #[arg(long)]
    pub float: bool,
    /// Float weights (.safetensors) for --float [default: the embedded float model].
    #[arg(long, value_name = "M.safetensors", requires = "float")]
    pub weights: Option<PathBuf>,
    /// Float config (.json) for --float [default: beside --weights].
    #[arg(long, value_name = "M.json", requires = "float")]
    pub config: Option<PathBuf>,
    /// Output tile edge of the int8 engine in pixels [default: a full-width band per thread,
    /// or 128 where bands would take over 1 GiB of scratch]; the output is the same for every
    /// tile size, only memory and time change.
    #[arg(long, value_name = "N", conflicts_with = "float")]
    pub tile: Option<usize>,
}

/// Runs a parsed command line.
///
/// # Errors
/// The first failure, as the one-line message to print.
pub fn run(cli: Cli) -> Result<(), CliError> {
    let reporter = Reporter::new(cli.quiet, cli.progress);
    match cli.command {
        Command::Extract(args) => extract::run_extract(&args, &reporter),
        Command::Match(args) => matching::run_match(&args, &reporter),
        Command::Flow(args) => flow::run_flow(&args, &reporter),
        Command::Eval(args) => eval::run_eval(&args),
        Command::Info(args) => info::run_info(&args),
    }
    .map_err(CliError::one_line)
}

#[cfg(test)]
mod tests {
    use super::CliError;

    #[test]
    fn one_line_joins_and_trims_line_breaks() {
        let same = CliError("a.png: no such file".into());
        assert_eq!(same.clone().one_line(), same);
        assert_eq!(
            CliError("a.jpg: cannot decode: not enough bytes\n".into()).one_line(),
            CliError("a.jpg: cannot decode: not enough bytes".into())
        );
        assert_eq!(
            CliError("first\r\n  second \n\nthird".into()).one_line(),
            CliError("first; second; third".into())
        );
    }
}

/// Progress bars and notes on stderr.
pub(crate) struct Reporter {
    pub(crate) quiet: bool,
    bars: MultiProgress,
}

impl Reporter {
    fn new(quiet: bool, progress: bool) -> Self {
        let target = if quiet {
            ProgressDrawTarget::hidden()
        } else if std::io::stderr().is_terminal() {
            ProgressDrawTarget::stderr()
        } else if progress {
            ProgressDrawTarget::term_like(Box::new(LogLines::default()))
        } else {
            ProgressDrawTarget::hidden()
        };
        Reporter {
            quiet,
            bars: MultiProgress::with_draw_target(target),
        }
    }

    pub(crate) fn bar(&self, len: u64, message: &str) -> ProgressBar {
        let bar = self.bars.add(ProgressBar::new(len));
        bar.set_style(
            ProgressStyle::with_template("{msg:>18} [{bar:30}] {pos}/{len} {elapsed} ETA {eta}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_message(message.to_string());
        bar
    }

    pub(crate) fn note(&self, line: &str) {
        if !self.quiet {
            self.bars.suspend(|| eprintln!("{line}"));
        }
    }
}

/// Progress bars as log lines, for `--progress` when stderr is not a terminal: each redraw's
/// bars joined on one line, at most one line every [`LogLines::EVERY`], cursor moves ignored.
#[derive(Debug, Default)]
struct LogLines {
    state: std::sync::Mutex<(Vec<String>, Option<std::time::Instant>)>,
}

impl LogLines {
    const EVERY: std::time::Duration = std::time::Duration::from_secs(5);

    fn push(&self, s: &str) {
        let s = s.trim();
        if let (false, Ok(mut state)) = (s.is_empty(), self.state.lock()) {
            state
                .0
                .push(s.split_whitespace().collect::<Vec<_>>().join(" "));
        }
    }
}

impl indicatif::TermLike for LogLines {
    fn width(&self) -> u16 {
        120
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.push(s);
        Ok(())
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.push(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        let Ok(mut state) = self.state.lock() else {
            return Ok(());
        };
        let due = state.1.is_none_or(|t| t.elapsed() >= Self::EVERY);
        if due && !state.0.is_empty() {
            eprintln!("{}", state.0.join("; "));
            state.1 = Some(std::time::Instant::now());
        }
        state.0.clear();
        Ok(())
    }
}

pub(crate) fn extension_of(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
}

/// Checks an output path before any work: the extension and that its directory exists.
pub(crate) fn check_output(path: &Path, extensions: &[&str], what: &str) -> Result<(), CliError> {
    let extension = extension_of(path);
    if !extension
        .as_deref()
        .is_some_and(|e| extensions.contains(&e))
    {
        let list: Vec<String> = extensions.iter().map(|e| format!(".{e}")).collect();
        return Err(CliError(format!(
            "{}: {what} must end in {}",
            path.display(),
            list.join(" or ")
        )));
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(CliError(format!(
            "{}: directory {} does not exist",
            path.display(),
            dir.display()
        )));
    }
    Ok(())
}

pub(crate) fn warn_if_untrained(backend: &Backend, reporter: &Reporter) {
    if backend.is_untrained() {
        reporter.note(
            "warning: the embedded model is a random-init test model (the shipped model was \
             missing at build time); its descriptors are not meaningful",
        );
    }
}

/// Writes `text` to stdout; a closed pipe (`autoscaler eval … | head`) is not an error.
pub(crate) fn print_stdout(text: &str) -> Result<(), CliError> {
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(CliError(format!("stdout: {e}")))
        }
        _ => Ok(()),
    }
}
