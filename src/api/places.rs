//! Places held at once, in all and per key, each given back when its holder drops it: the
//! WebSocket clients (per user), the HTTP connections (per client address) and the password
//! checks under way (per client address) are bounded by it.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

/// Places held now: in all, and per key (a key holding none is forgotten).
#[derive(Debug)]
pub struct Places<K> {
    held: Mutex<(u64, HashMap<K, u64>)>,
}

impl<K> Default for Places<K> {
    fn default() -> Self {
        Self { held: Mutex::new((0, HashMap::new())) }
    }
}

/// Why no place was given.
#[derive(Debug, PartialEq, Eq)]
pub enum Full {
    /// The key holds this many, its share.
    Key(u64),
    /// This many are held in all, the limit.
    All(u64),
}

impl<K: Eq + Hash + Clone> Places<K> {
    /// Places held now, in all.
    pub fn held(&self) -> u64 {
        self.held.lock().unwrap_or_else(|p| p.into_inner()).0
    }

    /// Keys holding a place now.
    pub fn keys(&self) -> usize {
        self.held.lock().unwrap_or_else(|p| p.into_inner()).1.len()
    }

    /// A place for `key` unless it holds `per_key` already (checked first) or `max` are held
    /// in all; a refusal takes nothing. Check and take are one step under the lock, so holders
    /// arriving together cannot pass the limits between them.
    pub fn take(self: &Arc<Self>, key: K, max: u64, per_key: u64) -> Result<Place<K>, Full> {
        let mut g = self.held.lock().unwrap_or_else(|p| p.into_inner());
        let (total, per) = &mut *g;
        let mine = per.get(&key).copied().unwrap_or(0);
        if mine >= per_key {
            return Err(Full::Key(mine));
        }
        if *total >= max {
            return Err(Full::All(*total));
        }
        *total += 1;
        per.insert(key.clone(), mine + 1);
        Ok(Place { places: self.clone(), key })
    }
}

/// A place taken from [`Places`], given back when dropped.
#[derive(Debug)]
pub struct Place<K: Eq + Hash> {
    places: Arc<Places<K>>,
    key: K,
}

impl<K: Eq + Hash> Drop for Place<K> {
    fn drop(&mut self) {
        let mut g = self.places.held.lock().unwrap_or_else(|p| p.into_inner());
        let (total, per) = &mut *g;
        *total = total.saturating_sub(1);
        if let Some(n) = per.get_mut(&self.key) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                per.remove(&self.key);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Full, Places};
    use std::sync::Arc;

    #[test]
    fn a_place_is_refused_at_either_limit_and_given_back_when_dropped() {
        let p = Arc::new(Places::<&str>::default());
        let a = p.take("otto", 3, 2).expect("first");
        let _b = p.take("otto", 3, 2).expect("second");
        assert_eq!(p.take("otto", 3, 2).err(), Some(Full::Key(2)), "a third of one key");
        let _c = p.take("vera", 3, 2).expect("another key's");
        assert_eq!(p.take("ada", 3, 2).err(), Some(Full::All(3)), "past the limit in all");
        assert_eq!((p.held(), p.keys()), (3, 2), "a refusal takes nothing");
        drop(a);
        assert_eq!(p.held(), 2);
        let _d = p.take("ada", 3, 2).expect("the place given back is taken again");
    }
}
