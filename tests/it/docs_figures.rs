//! The docs quote measured figures only between markers, `<!-- fig:KEY -->VALUE<!-- /fig -->`, and
//! each VALUE is the one `docs/generated/figures.md` holds for KEY, as written by
//! `scripts/refresh-figures` from the tests that measure it (`testkit::figure!`). A figure typed or
//! edited by hand, or a marker whose figure no test publishes any more, fails here.

#![allow(clippy::unwrap_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The generated table's rows: key → value.
fn generated() -> BTreeMap<String, String> {
    let text =
        std::fs::read_to_string("docs/generated/figures.md").expect("docs/generated/figures.md");
    let mut rows = BTreeMap::new();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix("| `") else {
            continue;
        };
        let Some((key, rest)) = rest.split_once("` | ") else {
            continue;
        };
        let Some((value, _command)) = rest.rsplit_once(" | `") else {
            continue;
        };
        assert!(
            rows.insert(key.to_string(), value.to_string()).is_none(),
            "figures.md: `{key}` twice"
        );
    }
    rows
}

fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            markdown_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "md")
            && !path.ends_with("generated/figures.md")
        {
            out.push(path);
        }
    }
}

/// Every `(key, value)` marked in `text`.
fn markers(text: &str) -> Vec<(String, String)> {
    let mut found = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("<!-- fig:") {
        let after = &rest[at + "<!-- fig:".len()..];
        let (key, after) = after.split_once(" -->").expect("a marker ends with ` -->`");
        let (value, after) = after
            .split_once("<!-- /fig -->")
            .expect("a marked value ends with `<!-- /fig -->`");
        found.push((key.to_string(), value.to_string()));
        rest = after;
    }
    found
}

#[test]
fn every_marked_figure_is_the_generated_one() {
    let table = generated();
    assert!(
        table.len() >= 10,
        "docs/generated/figures.md has only {} figures",
        table.len()
    );
    let mut files = vec![PathBuf::from("README.md")];
    markdown_files(Path::new("docs"), &mut files);
    let mut checked = 0;
    let mut wrong = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        for (key, value) in markers(&text) {
            checked += 1;
            match table.get(&key) {
                None => wrong.push(format!(
                    "{}: `{key}` is in no row of docs/generated/figures.md",
                    file.display()
                )),
                Some(v) if *v != value => wrong.push(format!(
                    "{}: `{key}` reads {value:?}, the generated figure is {v:?}",
                    file.display()
                )),
                Some(_) => {}
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "run scripts/refresh-figures:\n{}",
        wrong.join("\n")
    );
    assert!(
        checked >= 10,
        "only {checked} marked figures in README.md and docs/"
    );
}

#[test]
fn markers_are_read_as_written() {
    let text = "a <!-- fig:x.y -->1.5 mm<!-- /fig --> b <!-- fig:z.w -->2<!-- /fig -->";
    assert_eq!(
        markers(text),
        vec![("x.y".into(), "1.5 mm".into()), ("z.w".into(), "2".into())]
    );
}
