//! Parsing of the JSON objects crosta reads from files and checkpoint metadata (model and
//! train configs, trainer state): serde's derived `Deserialize` also accepts a JSON *array*
//! read field by field in declaration order, which would silently give a value to the wrong
//! field; here anything but an object is refused. Errors name the offending field's path
//! (`shards[3].episode_count: invalid value …`, via `serde_path_to_error`).

use serde::de::DeserializeOwned;

/// Parses `text` as a JSON object into `T`; the error (one line) says what was found.
pub fn parse<T: DeserializeOwned>(text: &str) -> Result<T, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let kind = match &v {
        serde_json::Value::Object(_) => return parse_with_path(text),
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Null => "null",
    };
    Err(format!(
        "expected a JSON object with named fields, found {kind}"
    ))
}

/// Parses `text` into `T`; a type or value error is prefixed with the field's path.
pub fn parse_with_path<T: DeserializeOwned>(text: &str) -> Result<T, String> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        if path == "." || path.is_empty() {
            e.inner().to_string()
        } else {
            format!("field '{path}': {}", e.inner())
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    struct Two {
        a: u32,
        b: u32,
    }

    #[test]
    fn objects_only() {
        let t: Two = parse(r#"{"a": 1, "b": 2}"#).unwrap();
        assert_eq!((t.a, t.b), (1, 2));
        let e = parse::<Two>("[1, 2]").unwrap_err();
        assert!(e.contains("array"), "{e}");
        assert!(parse::<Two>(r#"{"a": 1}"#).unwrap_err().contains("b"));
        let e = parse::<Two>(r#"{"a": 1, "b": "x"}"#).unwrap_err();
        assert!(e.starts_with("field 'b'"), "{e}");
        assert!(parse::<Two>("{").is_err());
    }
}
