//! `--config FILE`: server settings from a TOML file (e.g. a mounted ConfigMap).
//!
//! The file's keys are the subcommand's long flag names (`max-batch-size` or `max_batch_size`),
//! its values strings, numbers or booleans. Precedence, highest first: command-line flag,
//! environment variable, config file, built-in default. The file is merged by appending
//! `--flag value` for every key whose flag and environment variable are both absent, so clap
//! parses and checks the file's values exactly like flags, with the same error messages.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

/// Subcommands that take `--config`.
const CONFIGURABLE: &[&str] = &["serve", "demo", "eval"];

/// Environment variable naming the config file (as `--config` does).
pub const CONFIG_ENV: &str = "BEVVLM_CONFIG";

/// Returns `argv` with the config file's settings merged in (unchanged without a config file).
pub fn merge(cmd: &clap::Command, argv: Vec<OsString>) -> anyhow::Result<Vec<OsString>> {
    let strs: Vec<String> = argv
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    let Some((sub_name, sub_at)) = strs
        .iter()
        .enumerate()
        .skip(1)
        .find(|(_, a)| CONFIGURABLE.contains(&a.as_str()))
        .map(|(i, a)| (a.clone(), i))
    else {
        return Ok(argv);
    };
    let tail = &strs[sub_at + 1..];
    let path = config_path(tail).or_else(|| std::env::var_os(CONFIG_ENV).map(PathBuf::from));
    let Some(path) = path else {
        return Ok(argv);
    };
    let sub = cmd
        .find_subcommand(&sub_name)
        .context("internal: subcommand not found")?;
    let extra = settings_to_args(cmd, sub, &path, tail)?;
    let mut out = argv;
    out.extend(extra.into_iter().map(OsString::from));
    Ok(out)
}

/// `--config X` or `--config=X` among a subcommand's arguments.
fn config_path(args: &[String]) -> Option<PathBuf> {
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--" {
            break;
        }
        if a == "--config" {
            return it.next().map(PathBuf::from);
        }
        if let Some(v) = a.strip_prefix("--config=") {
            return Some(PathBuf::from(v));
        }
    }
    None
}

/// Whether `--name` is given among the arguments.
fn flag_given(args: &[String], name: &str) -> bool {
    let long = format!("--{name}");
    let with_eq = format!("--{name}=");
    args.iter()
        .take_while(|a| *a != "--")
        .any(|a| *a == long || a.starts_with(&with_eq))
}

/// The file's settings as extra `--flag value` arguments for `sub`.
///
/// A key that is a flag of another configurable subcommand only (`drain-timeout-s` for `eval`)
/// is skipped, so one file serves them all; a key no subcommand knows is an error.
fn settings_to_args(
    root: &clap::Command,
    sub: &clap::Command,
    path: &Path,
    given: &[String],
) -> anyhow::Result<Vec<String>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the config file {}", path.display()))?;
    let table: toml::Table = toml::from_str(&text)
        .with_context(|| format!("parsing the config file {}", path.display()))?;
    let mut out = Vec::new();
    for (key, value) in table {
        let name = key.replace('_', "-");
        let Some(arg) = sub
            .get_arguments()
            .find(|a| a.get_long() == Some(name.as_str()))
        else {
            let elsewhere = CONFIGURABLE.iter().any(|c| {
                root.find_subcommand(c)
                    .is_some_and(|s| s.get_arguments().any(|a| a.get_long() == Some(&name)))
            });
            if elsewhere {
                continue;
            }
            bail!(
                "{}: unknown setting `{key}` (the keys are the long flags of `{}`, see --help)",
                path.display(),
                CONFIGURABLE.join("` / `")
            );
        };
        if name == "config" {
            bail!(
                "{}: `config` cannot be set from a config file",
                path.display()
            );
        }
        if flag_given(given, &name) {
            continue; // the command line wins
        }
        if arg.get_env().is_some_and(|e| std::env::var_os(e).is_some()) {
            continue; // so does the environment
        }
        let takes_value = arg.get_action().takes_values();
        let rendered = match &value {
            toml::Value::String(s) => s.clone(),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Float(f) => f.to_string(),
            toml::Value::Boolean(b) if !takes_value => {
                if *b {
                    out.push(format!("--{name}"));
                }
                continue;
            }
            toml::Value::Boolean(b) => b.to_string(),
            _ => bail!(
                "{}: setting `{key}` must be a string, number or boolean",
                path.display()
            ),
        };
        if !takes_value {
            bail!(
                "{}: setting `{key}` is a switch: use true or false",
                path.display()
            );
        }
        out.push(format!("--{name}={rendered}"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd() -> clap::Command {
        clap::Command::new("t")
            .subcommand(
                clap::Command::new("eval")
                    .arg(clap::Arg::new("config").long("config"))
                    .arg(clap::Arg::new("queue-capacity").long("queue-capacity")),
            )
            .subcommand(
                clap::Command::new("serve")
                    .arg(clap::Arg::new("config").long("config"))
                    .arg(
                        clap::Arg::new("max-batch-size")
                            .long("max-batch-size")
                            .env("BEVVLM_TEST_CFG_MBS"),
                    )
                    .arg(clap::Arg::new("queue-capacity").long("queue-capacity"))
                    .arg(
                        clap::Arg::new("verbose")
                            .long("verbose")
                            .action(clap::ArgAction::SetTrue),
                    ),
            )
    }

    fn write(text: &str) -> (tempdir::Dir, PathBuf) {
        let d = tempdir::Dir::new();
        let p = d.0.join("c.toml");
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    mod tempdir {
        pub struct Dir(pub std::path::PathBuf);
        impl Dir {
            pub fn new() -> Self {
                use std::sync::atomic::{AtomicU32, Ordering};
                static N: AtomicU32 = AtomicU32::new(0);
                let p = std::env::temp_dir().join(format!(
                    "bevvlm-cfg-{}-{}",
                    std::process::id(),
                    N.fetch_add(1, Ordering::Relaxed)
                ));
                std::fs::create_dir_all(&p).unwrap();
                Dir(p)
            }
        }
        impl Drop for Dir {
            fn drop(&mut self) {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    fn argv(v: &[&str]) -> Vec<OsString> {
        v.iter().map(OsString::from).collect()
    }

    #[test]
    fn file_fills_in_what_flags_do_not_set() {
        let (_d, p) = write("max_batch_size = 4\nqueue-capacity = 9\nverbose = true\n");
        let p = p.to_string_lossy().into_owned();
        let out = merge(
            &cmd(),
            argv(&["t", "serve", "--config", &p, "--queue-capacity", "3"]),
        )
        .unwrap();
        let out: Vec<String> = out.into_iter().map(|s| s.into_string().unwrap()).collect();
        assert!(out.contains(&"--max-batch-size=4".to_string()), "{out:?}");
        assert!(out.contains(&"--verbose".to_string()), "{out:?}");
        assert!(
            !out.iter().any(|a| a.starts_with("--queue-capacity=")),
            "{out:?}"
        );
        let m = cmd().try_get_matches_from(out).unwrap();
        let s = m.subcommand_matches("serve").unwrap();
        assert_eq!(s.get_one::<String>("max-batch-size").unwrap(), "4");
        assert_eq!(s.get_one::<String>("queue-capacity").unwrap(), "3");
        assert!(s.get_flag("verbose"));
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let (_d, p) = write("max_batch = 4\n");
        let p = p.to_string_lossy().into_owned();
        let e = merge(&cmd(), argv(&["t", "serve", "--config", &p])).unwrap_err();
        assert!(
            format!("{e:#}").contains("unknown setting `max_batch`"),
            "{e:#}"
        );

        let (_d2, p2) = write("[queue-capacity]\nx = 1\n");
        let p2 = p2.to_string_lossy().into_owned();
        let e = merge(&cmd(), argv(&["t", "serve", &format!("--config={p2}")])).unwrap_err();
        assert!(
            format!("{e:#}").contains("`queue-capacity` must be"),
            "{e:#}"
        );

        let e = merge(
            &cmd(),
            argv(&["t", "serve", "--config", "/nonexistent/x.toml"]),
        )
        .unwrap_err();
        assert!(
            format!("{e:#}").contains("reading the config file"),
            "{e:#}"
        );
    }

    #[test]
    fn keys_of_another_subcommand_are_skipped() {
        let (_d, p) = write("max-batch-size = 4\nqueue-capacity = 9\n");
        let p = p.to_string_lossy().into_owned();
        let out = merge(&cmd(), argv(&["t", "eval", "--config", &p])).unwrap();
        let out: Vec<String> = out.into_iter().map(|s| s.into_string().unwrap()).collect();
        assert_eq!(out.last().unwrap(), "--queue-capacity=9", "{out:?}");
        assert!(!out.iter().any(|a| a.contains("max-batch-size")), "{out:?}");
    }

    #[test]
    fn without_a_config_argv_is_unchanged() {
        let a = argv(&["t", "serve", "--queue-capacity", "3"]);
        assert_eq!(merge(&cmd(), a.clone()).unwrap(), a);
        let a = argv(&["t", "plan", "--config", "x"]);
        assert_eq!(merge(&cmd(), a.clone()).unwrap(), a);
    }
}
