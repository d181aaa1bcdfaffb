use super::*;

fn record(token: &ApiToken, tenant: &str, role: Role) -> KeyRecord {
    KeyRecord::new(token, tenant.parse().unwrap(), role, String::new(), 0)
}

#[test]
fn tokens_round_trip_and_hide_their_secret() {
    let t = ApiToken::generate().unwrap();
    let text = t.reveal();
    assert!(text.starts_with("msk_"));
    assert_eq!(text.len(), 4 + KEY_ID_HEX + 1 + SECRET_HEX);
    assert_eq!(ApiToken::parse(&format!("{text}\n")).unwrap(), t);
    let debug = format!("{t:?}");
    assert!(!debug.contains(&text[4 + KEY_ID_HEX + 1..]), "{debug}");
    assert_ne!(ApiToken::generate().unwrap(), t, "random");
    for bad in [
        "",
        "msk_",
        "msk_0123456789abcdef",
        "msk_0123456789abcdef_00",
        &text.to_uppercase(),
        &text.replace("msk_", "mxk_"),
        &format!("{text}0"),
    ] {
        assert_eq!(ApiToken::parse(bad), Err(ParseError::Token), "{bad}");
    }
}

#[test]
fn key_set_authenticates_only_live_keys_with_their_secret() {
    let (a, b, c) = (
        ApiToken::generate().unwrap(),
        ApiToken::generate().unwrap(),
        ApiToken::generate().unwrap(),
    );
    let mut revoked = record(&c, "lab-b", Role::Operator);
    revoked.revoked_at_ms = Some(1);
    let set = KeySet::new([
        record(&a, "lab-a", Role::Operator),
        record(&b, "lab-b", Role::Viewer),
        revoked,
    ]);
    assert_eq!(set.active(), 2);
    let p = set.authenticate(&a.reveal()).unwrap();
    assert_eq!((p.tenant.as_str(), p.role), ("lab-a", Role::Operator));
    assert_eq!(p.key.as_ref(), Some(a.id()));
    assert_eq!(set.authenticate(&b.reveal()).unwrap().role, Role::Viewer);
    assert_eq!(set.authenticate(&c.reveal()), Err(AuthError::Invalid));
    // Right id, wrong secret.
    let forged = format!("msk_{}_{}", a.id(), "0".repeat(SECRET_HEX));
    assert_eq!(set.authenticate(&forged), Err(AuthError::Invalid));
    assert_eq!(set.authenticate("garbage"), Err(AuthError::Invalid));
}

#[test]
fn principals_see_their_tenant_admins_every_tenant() {
    let t = |s: &str| s.parse::<TenantId>().unwrap();
    let op = Principal {
        tenant: t("lab-a"),
        role: Role::Operator,
        key: None,
    };
    assert!(op.sees(&t("lab-a")));
    assert!(!op.sees(&t("lab-b")));
    let admin = Principal {
        role: Role::Admin,
        ..op.clone()
    };
    assert!(admin.sees(&t("lab-b")));
    assert!(Role::Operator.can_write() && !Role::Viewer.can_write());
}

#[test]
fn names_are_checked() {
    for ok in ["a", "lab-7", "x_y", &"a".repeat(63)] {
        assert!(ok.parse::<TenantId>().is_ok(), "{ok}");
    }
    for bad in ["", "-a", "A", "lab a", "é", &"a".repeat(64)] {
        assert!(bad.parse::<TenantId>().is_err(), "{bad}");
    }
    assert_eq!("viewer".parse::<Role>(), Ok(Role::Viewer));
    assert!("root".parse::<Role>().is_err());
    assert!("0123456789abcdef".parse::<KeyId>().is_ok());
    assert!("0123456789ABCDEF".parse::<KeyId>().is_err());
    assert_eq!(bearer("Bearer abc"), Some("abc"));
    assert_eq!(bearer("bearer  abc "), Some("abc"));
    assert_eq!(bearer("Basic abc"), None);
    assert_eq!(bearer("Bearer"), None);
}
