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

/// `EstimatorConfig` is internally tagged by `kind`; the schema is written by hand so that
/// `kind` sits in the same object as the variant's fields (the derived `allOf` would combine
/// `additionalProperties: false` with a separate `kind`, which no document satisfies).
impl utoipa::PartialSchema for crate::estimate::EstimatorConfig {
    fn schema() -> RefOr<Schema> {
        use crate::estimate::{EkfConfig, SdcConfig, UkfConfig};
        use utoipa::openapi::schema::OneOfBuilder;
        let variant = |kind: &str, doc: &str, s: RefOr<Schema>| match s {
            RefOr::T(Schema::Object(mut o)) => {
                let tag = ObjectBuilder::new()
                    .schema_type(Type::String)
                    .enum_values(Some([kind]))
                    .description(Some("Estimator kind."));
                o.properties.insert("kind".into(), tag.into());
                o.required.insert(0, "kind".into());
                o.description = Some(doc.into());
                RefOr::T(Schema::Object(o))
            }
            other => other,
        };
        OneOfBuilder::new()
            .item(variant(
                "ekf",
                "Extended Kalman filter (baseline).",
                <EkfConfig as utoipa::PartialSchema>::schema(),
            ))
            .item(variant(
                "sdc",
                "State-dependent coefficient estimator (thesis §4.3).",
                <SdcConfig as utoipa::PartialSchema>::schema(),
            ))
            .item(variant(
                "ukf",
                "Unscented Kalman filter.",
                <UkfConfig as utoipa::PartialSchema>::schema(),
            ))
            .description(Some(
                "Estimator settings, tagged by `kind`; every other member is optional (core defaults).",
            ))
            .into()
    }
}

impl utoipa::ToSchema for crate::estimate::EstimatorConfig {
    fn name() -> std::borrow::Cow<'static, str> {
        "EstimatorDto".into()
    }

    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        use crate::estimate::{EkfConfig, SdcConfig, UkfConfig};
        <EkfConfig as utoipa::ToSchema>::schemas(schemas);
        <SdcConfig as utoipa::ToSchema>::schemas(schemas);
        <UkfConfig as utoipa::ToSchema>::schemas(schemas);
    }
}
