//! docs/cli.md's reference section is the clap definitions' `--help`, so it cannot drift:
//! this test fails when a subcommand or flag changes without the page. `ADAPLAN_BLESS=1`
//! rewrites the section instead.

use adaplan::cli::reference;
use clap::CommandFactory;

const PAGE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/cli.md");

#[test]
fn the_cli_page_is_the_help_of_every_command() {
    let page = std::fs::read_to_string(PAGE).unwrap();
    let fresh =
        reference::refreshed(&page).expect("docs/cli.md has both generated-section markers");
    if std::env::var_os("ADAPLAN_BLESS").is_some() {
        let tmp = format!("{PAGE}.tmp");
        std::fs::write(&tmp, &fresh).unwrap();
        std::fs::rename(&tmp, PAGE).unwrap();
        return;
    }
    assert!(
        page == fresh,
        "docs/cli.md's reference section differs from `--help`; run ADAPLAN_BLESS=1 cargo test --release --test cli_doc"
    );
}

#[test]
fn every_subcommand_and_flag_is_on_the_page() {
    let page = std::fs::read_to_string(PAGE).unwrap();
    let mut missing = Vec::new();
    let mut stack = vec![(adaplan::cli::Cli::command(), "adaplan".to_string())];
    let mut commands = 0;
    while let Some((cmd, path)) = stack.pop() {
        commands += 1;
        if !page.contains(&format!("### `{path}`")) {
            missing.push(path.clone());
        }
        for a in cmd.get_arguments().filter(|a| !a.is_hide_set()) {
            if let Some(l) = a.get_long()
                && !page.contains(&format!("--{l}"))
            {
                missing.push(format!("{path} --{l}"));
            }
        }
        for s in cmd
            .get_subcommands()
            .filter(|s| !s.is_hide_set() && s.get_name() != "help")
        {
            stack.push((s.clone(), format!("{path} {}", s.get_name())));
        }
    }
    assert!(commands > 20, "only {commands} commands walked");
    assert!(missing.is_empty(), "not on docs/cli.md: {missing:?}");
}
