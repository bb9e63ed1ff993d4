//! The JSON-lines driver shared by `pose` and `fk`: one JSON line out for every line in, in order,
//! flushed as it goes so a script can talk to the tool line by line. A line that fails is answered
//! in place with `{"line":N,"error":"…"}` and the rest are still answered.

use super::EXIT_LINE_FAILED;
use anyhow::Context;
use serde_json::{Value, json};
use std::io::{BufRead, Write};
use std::process::ExitCode;

/// Answers every line of stdin with `answer`; the exit code is 1 if any line failed.
pub fn answer_lines(answer: impl Fn(&str) -> Result<Value, String>) -> anyhow::Result<ExitCode> {
    let stdin = std::io::stdin();
    let stdout = std::io::stdout();
    let failed = answer_stream(stdin.lock(), stdout.lock(), answer)?;
    Ok(if failed > 0 {
        ExitCode::from(EXIT_LINE_FAILED)
    } else {
        ExitCode::SUCCESS
    })
}

/// Answers every line of `input` on `output`; returns how many lines failed.
pub fn answer_stream(
    mut input: impl BufRead,
    mut output: impl Write,
    answer: impl Fn(&str) -> Result<Value, String>,
) -> anyhow::Result<usize> {
    let mut failed = 0;
    let mut buf = Vec::new();
    for number in 1.. {
        buf.clear();
        if input
            .read_until(b'\n', &mut buf)
            .context("cannot read standard input")?
            == 0
        {
            break;
        }
        let result = match std::str::from_utf8(&buf) {
            Err(_) => Err("the line is not valid UTF-8".to_string()),
            Ok(text) => {
                let text = text.trim_end_matches(['\n', '\r']);
                if text.trim().is_empty() {
                    Err("empty line: expected one JSON object".to_string())
                } else {
                    answer(text)
                }
            }
        };
        let reply = result.unwrap_or_else(|error| {
            failed += 1;
            json!({"line": number, "error": error})
        });
        serde_json::to_writer(&mut output, &reply).context("cannot write standard output")?;
        output
            .write_all(b"\n")
            .context("cannot write standard output")?;
        output.flush().context("cannot write standard output")?;
    }
    Ok(failed)
}

/// Reads one line into `T` with the REST API's reader (`rest::input::Body`), so a line's error
/// names its field (`guess.z_m`) exactly as a request body's does.
pub fn read<T: serde::de::DeserializeOwned>(line: &str) -> Result<T, String> {
    crate::rest::read_json::<T>(line.as_bytes()).map_err(|e| {
        let message = e.message();
        match e.field() {
            _ if e.code() == "malformed_json" => format!(
                "malformed JSON: {}",
                message.trim_start_matches("the body is not valid JSON: ")
            ),
            Some("body") => format!("the input {message}"),
            Some(field) => format!("field `{field}`: {message}"),
            None => message.to_string(),
        }
    })
}

/// A number for JSON: infinity and NaN have no JSON form and become null; −0 prints as 0.
pub fn number(v: f64) -> Value {
    if v.is_finite() {
        json!(v + 0.0)
    } else {
        Value::Null
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_line_is_answered_in_order_and_failures_are_counted() {
        let input = b"{\"a\":1}\nnot json\n\n{\"a\":2}\r\n" as &[u8];
        let mut out = Vec::new();
        let failed = answer_stream(input, &mut out, |line| {
            let v: Value = read(line)?;
            Ok(json!({"echo": v["a"]}))
        })
        .unwrap();
        let lines: Vec<Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(failed, 2);
        assert_eq!(lines.len(), 4);
        assert_eq!(lines[0], json!({"echo": 1}));
        assert_eq!(lines[1]["line"], 2);
        assert!(
            lines[1]["error"]
                .as_str()
                .unwrap()
                .starts_with("malformed JSON")
        );
        assert_eq!(lines[2]["line"], 3);
        assert_eq!(lines[3], json!({"echo": 2}));
    }
}
