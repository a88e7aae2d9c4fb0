//! Column types rows decode through (`#[sqlx(try_from = "...")]` on a `FromRow` field): what
//! the schema stores as BIGINT or TEXT (mod.rs: every flag a BIGINT, JSON as TEXT), read back
//! as what it means, so every row type derives or implements `FromRow` and no query maps
//! columns by hand.

use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

/// A 0/1 BIGINT flag.
#[derive(sqlx::Type)]
#[sqlx(transparent)]
pub(super) struct Flag(i64);

impl From<Flag> for bool {
    fn from(f: Flag) -> bool {
        f.0 != 0
    }
}

/// A JSON TEXT column. NULL reads as none; so does text that is not JSON, which only a hand
/// edit of the database could store (every writer serializes a `Value`).
#[derive(sqlx::Type)]
#[sqlx(transparent)]
pub(super) struct JsonText(Option<String>);

impl From<JsonText> for Option<Value> {
    fn from(t: JsonText) -> Option<Value> {
        t.0.and_then(|s| serde_json::from_str(&s).ok())
    }
}

impl From<JsonText> for Value {
    fn from(t: JsonText) -> Value {
        Option::<Value>::from(t).unwrap_or(Value::Null)
    }
}

/// Column `name` of `r` read as TEXT and parsed into what it names (a stored enum), for the
/// `FromRow` impls that cannot be derived (two columns into one field); an unknown name is
/// a decode error that names the column and the value.
pub(super) fn parsed<T: TryFrom<String, Error = String>>(r: &AnyRow, name: &str) -> sqlx::Result<T> {
    let s: String = r.try_get(name)?;
    T::try_from(s).map_err(|e| sqlx::Error::ColumnDecode { index: name.to_string(), source: e.into() })
}

/// A segment stored as two BIGINT columns `{prefix}_start` and `{prefix}_len`.
pub(super) fn segment(r: &AnyRow, prefix: &str) -> sqlx::Result<(i64, i64)> {
    Ok((r.try_get(format!("{prefix}_start").as_str())?, r.try_get(format!("{prefix}_len").as_str())?))
}
