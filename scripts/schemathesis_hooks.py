# Schemathesis hooks for scripts/schemathesis.sh: a check that no response body leaks the
# server's internals (SQL, file paths, Rust panics or debug output, stack traces), which a client
# must never see whatever it sends.
import re

import schemathesis

# What internals look like in a body. Each pattern is specific enough not to match the API's own
# words (field names, limits, "internal error").
LEAKS = [
    ("SQL text", re.compile(r"\b(SELECT\s.+\sFROM|INSERT\s+INTO|UPDATE\s+\w+\s+SET|DELETE\s+FROM|sqlite|sqlx|SQLITE_)", re.I)),
    ("a file path", re.compile(r"(/home/|/work/|/tmp/|/usr/|/root/|\.rs:\d+|\.db\b|src/[\w/]+\.rs|C:\\\\)")),
    ("a Rust panic", re.compile(r"(panicked at|thread '.*' panicked|RUST_BACKTRACE|called `(Option|Result)::unwrap\(\)`)")),
    ("Rust debug output", re.compile(r"\b(Some|None|Ok|Err)\(|\b[A-Z][A-Za-z]+ \{ [a-z_]+: |\bError \{|Utf8Error|ParseFloatError|ParseIntError")),
    ("a stack trace", re.compile(r"(stack backtrace|\bat \S+\.rs:\d+|<unknown>|\bbacktrace\b)", re.I)),
]

# Responses whose body is data the caller asked for, not an error: the OpenAPI document itself
# describes the API in words, and figures and CSV are generated from stored numbers.
NOT_CHECKED = ("/api/v1/openapi.json",)


@schemathesis.check
def no_internals_leaked(ctx, response, case):
    if case.path in NOT_CHECKED:
        return None
    text = response.text or ""
    for what, pattern in LEAKS:
        m = pattern.search(text)
        if m:
            raise AssertionError(f"the response leaks {what}: {m.group(0)!r} in {text[:300]!r}")
    return None
