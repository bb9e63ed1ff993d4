//! Text a client or an operator chose, made safe for the server's log: control characters
//! (newlines that would forge a log line, ANSI escapes that would repaint a terminal, bidi
//! overrides) are escaped and the length is capped. Free text that may name a patient (an
//! emergency stop's reason, a lease note) is never logged at all: it is audit data and goes to
//! the database; only its length is logged.

/// Longest piece of chosen text kept in a log line, characters (ours).
pub const LOGGED_TEXT_MAX: usize = 64;

/// `text` with every control or bidi-formatting character escaped (`\n`, `\u{1b}`), at most
/// [`LOGGED_TEXT_MAX`] characters of it, an ellipsis marking a cut.
pub fn escaped(text: &str) -> String {
    let mut out = String::new();
    for (i, c) in text.chars().enumerate() {
        if i == LOGGED_TEXT_MAX {
            out.push('…');
            break;
        }
        if c.is_control()
            || matches!(c, '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
        {
            out.extend(c.escape_default());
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
    fn control_characters_are_escaped_and_long_text_cut() {
        let e = escaped("ann\nINFO forged line \u{1b}[31mred\u{202e}");
        assert!(!e.chars().any(char::is_control), "{e}");
        assert!(
            e.contains("\\n") && e.contains("\\u{1b}") && e.contains("\\u{202e}"),
            "{e}"
        );
        assert_eq!(escaped("plain name"), "plain name");
        let long = escaped(&"x".repeat(500));
        assert_eq!(long.chars().count(), LOGGED_TEXT_MAX + 1);
    }
}
