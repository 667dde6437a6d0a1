//! The README's command reference against the binary: every long flag that `detr-pose <command>
//! --help` lists appears in the README's "Command reference" block under that command, and every
//! flag the block lists for a command exists, so the synopsis cannot fall behind the parser.

use std::collections::BTreeSet;
use std::process::Command;

/// The subcommands, as typed (the baseline's method included).
const COMMANDS: [&str; 14] = [
    "generate",
    "merge",
    "sheet",
    "demo",
    "train",
    "eval",
    "export",
    "calibrate",
    "baseline pca",
    "forward",
    "predict",
    "pose3d",
    "pose3d-eval",
    "serve",
];

/// The `--long` flags a help text lists (`--help` and `--version` aside).
fn help_flags(command: &str) -> BTreeSet<String> {
    let mut args: Vec<&str> = command.split(' ').collect();
    args.push("--help");
    let output = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(&args)
        .output()
        .expect("the binary runs");
    assert!(output.status.success(), "{command} --help");
    let text = String::from_utf8_lossy(&output.stdout);
    text.lines()
        .filter_map(|line| {
            let line = line.trim_start();
            // Option lines start with `-x, --long` or `--long`.
            let line = line.strip_prefix('-').map_or(line, |rest| {
                if rest.starts_with('-') {
                    line
                } else {
                    rest.split_once(", ").map_or(line, |(_, long)| long)
                }
            });
            let flag: String = line
                .strip_prefix("--")?
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            (!flag.is_empty()).then(|| format!("--{flag}"))
        })
        .filter(|flag| flag != "--help" && flag != "--version")
        .collect()
}

/// The README's command reference: for each `detr-pose <command>` line group of the fenced block
/// under "## Command reference", the `--flags` it names.
fn readme_flags() -> Vec<(String, BTreeSet<String>)> {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md"))
        .expect("README.md");
    let section = readme
        .split("\n## Command reference")
        .nth(1)
        .expect("README has a `## Command reference` section");
    let section = section.split("\n## ").next().expect("section text");
    let block = section
        .split("```")
        .nth(1)
        .expect("the section holds a fenced block");
    let mut groups: Vec<(String, BTreeSet<String>)> = Vec::new();
    for line in block.lines() {
        if let Some(rest) = line.strip_prefix("detr-pose ") {
            let name = COMMANDS
                .iter()
                .filter(|c| {
                    rest.starts_with(*c)
                        && rest[c.len()..]
                            .chars()
                            .next()
                            .is_none_or(char::is_whitespace)
                })
                .max_by_key(|c| c.len())
                .unwrap_or_else(|| panic!("README names an unknown command: {line}"));
            groups.push((name.to_string(), BTreeSet::new()));
        }
        let Some((_, flags)) = groups.last_mut() else {
            continue;
        };
        for (i, _) in line.match_indices("--") {
            let flag: String = line[i + 2..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            if !flag.is_empty() {
                flags.insert(format!("--{flag}"));
            }
        }
    }
    groups
}

#[test]
fn the_command_reference_lists_every_flag_of_every_command() {
    let groups = readme_flags();
    for command in COMMANDS {
        let listed = groups
            .iter()
            .find(|(name, _)| name == command)
            .map(|(_, flags)| flags.clone())
            .unwrap_or_else(|| panic!("README's command reference has no `detr-pose {command}`"));
        let parsed = help_flags(command);
        let missing: Vec<&String> = parsed.difference(&listed).collect();
        assert!(
            missing.is_empty(),
            "README's `detr-pose {command}` lacks {missing:?}"
        );
        let unknown: Vec<&String> = listed.difference(&parsed).collect();
        assert!(
            unknown.is_empty(),
            "README's `detr-pose {command}` names flags the parser does not know: {unknown:?}"
        );
    }
}
