//! Checks made before any service starts, so that a run that cannot work
//! stops at once with the fix instead of after its services came up, and a
//! service that dies shows why on the launcher's own output.

use std::path::Path;
use std::process::Command;

/// Whether the oracle's secret is where it must be: with
/// `oracle.backend = "gemini"`, the API key in the environment.
pub fn check_oracle_key(cfg: &roved_runtime::config::RunConfig, env: &dyn Fn(&str) -> Option<String>) -> Result<(), String> {
    match cfg.oracle.backend {
        roved_runtime::config::OracleKind::Gemini => roved_runtime::config::gemini_key(env).map(drop),
        roved_runtime::config::OracleKind::Scripted | roved_runtime::config::OracleKind::Human => Ok(()),
    }
}

/// Whether Meta-World (in the venv's `python`) has `task`; else an error
/// that names the setting and lists the tasks there are.
pub fn check_task(python: &Path, task: &str) -> Result<(), String> {
    const SCRIPT: &str =
        "import sys, metaworld.env_dict as d\nnames = sorted(d.ALL_V3_ENVIRONMENTS)\nif sys.argv[1] not in names:\n    print(' '.join(names))\n    sys.exit(3)";
    let out = Command::new(python)
        .args(["-c", SCRIPT, task])
        .output()
        .map_err(|e| format!("running {} ({e}): make the venv with deploy/setup.sh", python.display()))?;
    match out.status.code() {
        Some(0) => Ok(()),
        Some(3) => Err(format!("env.task = {task:?} is not a Meta-World v3 task; one of: {}", String::from_utf8_lossy(&out.stdout).trim())),
        _ => Err(format!(
            "cannot list Meta-World's tasks with {} ({}): {}",
            python.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        )),
    }
}

/// The last `n` lines of a service's log that say something went wrong
/// (error, panic, exception), or its last `n` lines when none does.
pub fn last_errors(log: &str, n: usize) -> Vec<String> {
    let bad = |l: &&str| {
        let l = l.to_ascii_lowercase();
        l.contains("error") || l.contains("panic") || l.contains("exception")
    };
    let plain = strip_ansi(log);
    let lines: Vec<&str> = plain.lines().filter(|l| !l.trim().is_empty()).collect();
    let errors: Vec<&str> = lines.iter().copied().filter(bad).collect();
    let pick = if errors.is_empty() { &lines } else { &errors };
    pick[pick.len().saturating_sub(n)..].iter().map(|l| l.to_string()).collect()
}

/// `text` without terminal colour codes (`ESC [ ... m`).
fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_error_lines_are_picked_over_the_rest() {
        let log = "start\nINFO ready\nERROR bad thing\n  at frame\nError: Invalid MT env name\nINFO bye\n";
        assert_eq!(last_errors(log, 1), vec!["Error: Invalid MT env name"]);
        assert_eq!(last_errors(log, 5), vec!["ERROR bad thing", "Error: Invalid MT env name"]);
        assert_eq!(last_errors("a\nb\nc\n", 2), vec!["b", "c"], "no error: the last lines");
        assert_eq!(last_errors("\x1b[2m12:00\x1b[0m \x1b[31mERROR\x1b[0m gone\n", 1), vec!["12:00 ERROR gone"], "colours stripped");
    }

    #[test]
    fn an_unknown_task_is_refused_naming_it_and_listing_the_real_ones() {
        let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
        assert_eq!(check_task(&python, "drawer-close-v3"), Ok(()));
        let e = check_task(&python, "not-a-task-v3").unwrap_err();
        assert!(e.contains("\"not-a-task-v3\"") && e.contains("drawer-close-v3") && e.contains("button-press-v3"), "{e}");
        let e = check_task(Path::new("/nonexistent/python"), "drawer-close-v3").unwrap_err();
        assert!(e.contains("deploy/setup.sh"), "{e}");
    }
}
