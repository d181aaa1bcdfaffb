//! Schema-only element types: what the OpenAPI document says about the items of a
//! fixed-length array whose items have a range (`rho`: each in [0, 1]; `friction`: each
//! ≥ 0). A field keeps its Rust type and names one of these as its `value_type`
//! (`#[schema(value_type = [Fraction; 5], inline)]`); the rule itself is checked by the
//! type's `validate`, which the API tests hold to the same bounds.

use utoipa::openapi::RefOr;
use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, Schema, SchemaFormat, Type};

fn number() -> ObjectBuilder {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)))
}

/// A number in [0, 1] (an SDC weight).
pub struct Fraction;

impl utoipa::PartialSchema for Fraction {
    fn schema() -> RefOr<Schema> {
        number().minimum(Some(0.0)).maximum(Some(1.0)).into()
    }
}

impl utoipa::ToSchema for Fraction {}

/// A number ≥ 0.
pub struct NonNegative;

impl utoipa::PartialSchema for NonNegative {
    fn schema() -> RefOr<Schema> {
        number().minimum(Some(0.0)).into()
    }
}

impl utoipa::ToSchema for NonNegative {}

/// A number > 0.
pub struct Positive;

impl utoipa::PartialSchema for Positive {
    fn schema() -> RefOr<Schema> {
        number().exclusive_minimum(Some(0.0)).into()
    }
}

impl utoipa::ToSchema for Positive {}
