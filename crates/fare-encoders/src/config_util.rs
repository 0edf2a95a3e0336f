//! Field-by-field reading of `config.json` objects, so an invalid value is reported with the
//! name of its field (serde's own messages only give a line and column).

use serde_json::{Map, Value};

use crate::error::{EncoderError, Result};

/// A parsed JSON object plus the path it came from, for error messages.
pub(crate) struct Fields<'a> {
    pub obj: &'a Map<String, Value>,
    pub path: &'a str,
}

impl<'a> Fields<'a> {
    pub fn new(value: &'a Value, path: &'a str) -> Result<Self> {
        let obj = value
            .as_object()
            .ok_or_else(|| EncoderError::config(path, "<root>", "not a JSON object"))?;
        Ok(Self { obj, path })
    }

    fn err(&self, field: &str, reason: impl Into<String>) -> EncoderError {
        EncoderError::config(self.path, field, reason)
    }

    fn present(&self, field: &str) -> Option<&'a Value> {
        self.obj.get(field).filter(|v| !v.is_null())
    }

    pub fn usize_or(&self, field: &str, default: usize) -> Result<usize> {
        match self.present(field) {
            None => Ok(default),
            Some(v) => self.as_usize(field, v),
        }
    }

    pub fn opt_usize(&self, field: &str) -> Result<Option<usize>> {
        self.present(field)
            .map(|v| self.as_usize(field, v))
            .transpose()
    }

    fn as_usize(&self, field: &str, v: &Value) -> Result<usize> {
        v.as_u64()
            .map(|u| u as usize)
            .ok_or_else(|| self.err(field, format!("expected a non-negative integer, got {v}")))
    }

    pub fn f64_or(&self, field: &str, default: f64) -> Result<f64> {
        match self.present(field) {
            None => Ok(default),
            Some(v) => v
                .as_f64()
                .ok_or_else(|| self.err(field, format!("expected a number, got {v}"))),
        }
    }

    pub fn bool_or(&self, field: &str, default: bool) -> Result<bool> {
        match self.present(field) {
            None => Ok(default),
            Some(v) => v
                .as_bool()
                .ok_or_else(|| self.err(field, format!("expected a boolean, got {v}"))),
        }
    }

    pub fn string_or(&self, field: &str, default: &str) -> Result<String> {
        match self.present(field) {
            None => Ok(default.to_string()),
            Some(v) => v
                .as_str()
                .map(str::to_string)
                .ok_or_else(|| self.err(field, format!("expected a string, got {v}"))),
        }
    }

    fn array(&self, field: &str) -> Result<Option<&'a Vec<Value>>> {
        match self.present(field) {
            None => Ok(None),
            Some(v) => v
                .as_array()
                .map(Some)
                .ok_or_else(|| self.err(field, format!("expected an array, got {v}"))),
        }
    }

    pub fn usize_vec_or(&self, field: &str, default: &[usize]) -> Result<Vec<usize>> {
        match self.array(field)? {
            None => Ok(default.to_vec()),
            Some(a) => a.iter().map(|v| self.as_usize(field, v)).collect(),
        }
    }

    pub fn bool_vec_or(&self, field: &str, default: &[bool]) -> Result<Vec<bool>> {
        match self.array(field)? {
            None => Ok(default.to_vec()),
            Some(a) => a
                .iter()
                .map(|v| {
                    v.as_bool()
                        .ok_or_else(|| self.err(field, format!("expected booleans, got {v}")))
                })
                .collect(),
        }
    }

    pub fn f32_vec_or(&self, field: &str, default: &[f32]) -> Result<Vec<f32>> {
        match self.array(field)? {
            None => Ok(default.to_vec()),
            Some(a) => a
                .iter()
                .map(|v| {
                    v.as_f64()
                        .map(|f| f as f32)
                        .ok_or_else(|| self.err(field, format!("expected numbers, got {v}")))
                })
                .collect(),
        }
    }

    pub fn check(&self, ok: bool, field: &str, reason: impl Into<String>) -> Result<()> {
        if ok {
            Ok(())
        } else {
            Err(self.err(field, reason))
        }
    }
}

/// Reads and parses a JSON file.
pub(crate) fn read_json(path: &std::path::Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| EncoderError::io(path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| EncoderError::config(&path.display().to_string(), "<json>", e.to_string()))
}
