//! Sign-in backoff: every password attempt spends one token of its account's bucket and one
//! of its address's (GCRA, `governor`), so guessing is slow, and argon2 (~50 ms of a core per
//! attempt) cannot be used to load the server. Unknown names cost an attempt too, and their
//! check runs argon2 on a dummy hash, so the answer's timing does not tell which names exist.

use super::{App, AppError, AppResult};
use crate::store::UserRow;
use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota};
use std::net::IpAddr;
use std::num::NonZeroU32;
use std::sync::OnceLock;
use std::time::Duration;

/// Attempts an account may make at once, then one per [`ACCOUNT_EVERY`].
pub const ACCOUNT_BURST: u32 = 10;
/// The refill period of an account's attempts.
pub const ACCOUNT_EVERY: Duration = Duration::from_secs(30);
/// Attempts an address may make at once, then one per [`ADDRESS_EVERY`].
pub const ADDRESS_BURST: u32 = 20;
/// The refill period of an address's attempts.
pub const ADDRESS_EVERY: Duration = Duration::from_secs(3);
/// Keys kept before the fully refilled ones are dropped (names are the client's choice).
const MAX_KEYS: usize = 10_000;

/// The two limiters.
pub struct SignInLimits {
    accounts: DefaultKeyedRateLimiter<String>,
    addresses: DefaultKeyedRateLimiter<IpAddr>,
}

impl Default for SignInLimits {
    fn default() -> Self {
        let quota = |every: Duration, burst: u32| {
            Quota::with_period(every)
                .expect("a non-zero period")
                .allow_burst(NonZeroU32::new(burst).expect("> 0"))
        };
        SignInLimits {
            accounts: DefaultKeyedRateLimiter::keyed(quota(ACCOUNT_EVERY, ACCOUNT_BURST)),
            addresses: DefaultKeyedRateLimiter::keyed(quota(ADDRESS_EVERY, ADDRESS_BURST)),
        }
    }
}

impl SignInLimits {
    /// Spends an attempt of `name` (case-folded) and of `address`; `Err(wait)` when either
    /// has none left.
    pub fn attempt(&self, name: &str, address: Option<IpAddr>) -> Result<(), Duration> {
        if self.accounts.len() > MAX_KEYS {
            self.accounts.retain_recent();
        }
        if self.addresses.len() > MAX_KEYS {
            self.addresses.retain_recent();
        }
        let now = DefaultClock::default().now();
        if let Some(a) = address {
            self.addresses.check_key(&a).map_err(|n| n.wait_time_from(now))?;
        }
        self.accounts.check_key(&name.trim().to_lowercase()).map_err(|n| n.wait_time_from(now))
    }
}

/// How a sign-in attempt ended.
#[derive(Debug)]
pub enum SignIn {
    /// The name and password match.
    Ok(UserRow),
    /// Wrong name or password (which, is not said).
    Wrong,
    /// No attempt left for this account or address: wait this long.
    Wait(Duration),
}

impl App {
    /// A password sign-in: spends an attempt, then checks the password with argon2 on a
    /// blocking thread (50 ms of hashing never holds up the runtime), on a dummy hash for
    /// unknown names so that the timing tells no names apart.
    pub async fn sign_in(&self, name: &str, password: &str, address: Option<IpAddr>) -> AppResult<SignIn> {
        if let Err(wait) = self.signin.attempt(name, address) {
            return Ok(SignIn::Wait(wait));
        }
        let user = self.store.user_by_name(name.trim()).await?;
        let hash =
            user.as_ref().and_then(|u| u.password_hash.clone()).unwrap_or_else(|| dummy_hash().to_string());
        let password = password.to_string();
        let verified = tokio::task::spawn_blocking(move || verify_password(&password, &hash))
            .await
            .map_err(|e| AppError::Internal(e.to_string()))?;
        Ok(match user {
            Some(u) if verified && u.password_hash.is_some() => SignIn::Ok(u),
            _ => SignIn::Wrong,
        })
    }
}

/// Checks a password against a stored PHC string.
pub fn verify_password(pw: &str, phc: &str) -> bool {
    use argon2::password_hash::{PasswordHash, PasswordVerifier};
    PasswordHash::new(phc).is_ok_and(|h| argon2::Argon2::default().verify_password(pw.as_bytes(), &h).is_ok())
}

/// An argon2id hash of a password nobody has, to verify against when the name is unknown.
pub fn dummy_hash() -> &'static str {
    static HASH: OnceLock<String> = OnceLock::new();
    HASH.get_or_init(|| {
        use argon2::password_hash::{PasswordHasher, SaltString};
        let salt = SaltString::encode_b64(b"preflab-dummy-salt").expect("a valid salt");
        argon2::Argon2::default().hash_password(b"no account has this", &salt).expect("hashes").to_string()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_account_gets_its_burst_then_waits_and_others_are_not_held_up() {
        let l = SignInLimits::default();
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        for _ in 0..ACCOUNT_BURST {
            l.attempt("Rita", Some(ip)).unwrap();
        }
        let wait = l.attempt(" rita ", Some(ip)).unwrap_err();
        assert!(wait > ACCOUNT_EVERY / 2 && wait <= ACCOUNT_EVERY, "{wait:?}");
        l.attempt("someone-else", Some(ip)).unwrap();
        // One address guessing many names is held up too.
        let other: IpAddr = "10.0.0.2".parse().unwrap();
        let refused =
            (0..ADDRESS_BURST + 5).filter(|i| l.attempt(&format!("name-{i}"), Some(other)).is_err()).count();
        assert_eq!(refused, 5);
    }
}
