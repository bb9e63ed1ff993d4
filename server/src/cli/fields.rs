//! Reads the fields of one JSON input object with errors that name the field: serde's own
//! messages say "expected f64" without saying which key, which is no help at line 4000 of a script.

use serde_json::{Map, Value};

/// The fields of one JSON object, with the path that leads to it (`""` or `"guess."`).
pub struct Fields<'a> {
    map: &'a Map<String, Value>,
    path: String,
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

impl<'a> Fields<'a> {
    /// The value must be an object whose keys are all in `known`.
    pub fn object(value: &'a Value, path: &str, known: &[&str]) -> Result<Self, String> {
        let Value::Object(map) = value else {
            let what = if path.is_empty() {
                "the input".to_string()
            } else {
                format!("field `{}`", path.trim_end_matches('.'))
            };
            return Err(format!("{what} must be a JSON object, got {}", kind(value)));
        };
        if let Some(unknown) = map.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(format!(
                "unknown field `{path}{unknown}`; expected one of: {}",
                known.join(", ")
            ));
        }
        Ok(Self {
            map,
            path: path.to_string(),
        })
    }

    fn name(&self, key: &str) -> String {
        format!("{}{key}", self.path)
    }

    /// A required number.
    pub fn number(&self, key: &str) -> Result<f64, String> {
        match self.map.get(key) {
            None => Err(format!("missing field `{}`", self.name(key))),
            Some(v) => self.as_number(key, v),
        }
    }

    /// An optional number with a default.
    pub fn number_or(&self, key: &str, default: f64) -> Result<f64, String> {
        match self.map.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(v) => self.as_number(key, v),
        }
    }

    fn as_number(&self, key: &str, v: &Value) -> Result<f64, String> {
        v.as_f64().ok_or_else(|| {
            format!(
                "field `{}` must be a number, got {}",
                self.name(key),
                kind(v)
            )
        })
    }

    /// A required array of exactly four numbers.
    pub fn four_numbers(&self, key: &str) -> Result<[f64; 4], String> {
        let name = self.name(key);
        let v = self
            .map
            .get(key)
            .ok_or_else(|| format!("missing field `{name}`"))?;
        let items = v
            .as_array()
            .filter(|a| a.len() == 4)
            .ok_or_else(|| format!("field `{name}` must be an array of 4 numbers (legs 1-4)"))?;
        let mut out = [0.0; 4];
        for (i, item) in items.iter().enumerate() {
            out[i] = item.as_f64().ok_or_else(|| {
                format!("field `{name}[{i}]` must be a number, got {}", kind(item))
            })?;
        }
        Ok(out)
    }

    /// An optional nested object.
    pub fn object_or_none(&self, key: &str, known: &[&str]) -> Result<Option<Fields<'a>>, String> {
        match self.map.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => Fields::object(v, &format!("{}.", self.name(key)), known).map(Some),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn errors_name_the_field() {
        let v = json!({"x_m": "one", "rods": [1, 2, 3]});
        let f = Fields::object(&v, "", &["x_m", "rods", "z_m"]).unwrap();
        assert_eq!(
            f.number("x_m").unwrap_err(),
            "field `x_m` must be a number, got a string"
        );
        assert_eq!(f.number("z_m").unwrap_err(), "missing field `z_m`");
        assert!(f.four_numbers("rods").unwrap_err().contains("`rods`"));
        assert_eq!(f.number_or("absent", 2.5), Ok(2.5));
        let err = Fields::object(&v, "", &["x_m"]).err().unwrap();
        assert!(err.contains("unknown field `rods`"), "{err}");
    }

    #[test]
    fn nested_fields_carry_their_path() {
        let v = json!({"guess": {"x_m": true}});
        let f = Fields::object(&v, "", &["guess"]).unwrap();
        let g = f.object_or_none("guess", &["x_m"]).unwrap().unwrap();
        assert_eq!(
            g.number("x_m").unwrap_err(),
            "field `guess.x_m` must be a number, got a boolean"
        );
    }
}
