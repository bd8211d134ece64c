@0x9503c14e570927f9;
# Users, roles and sessions. The store and the password hashes stay in the approval process.

enum Role {
  # What a user may do.
  viewer @0;
  # Reads everything, changes nothing.
  operator @1;
  # Asks for and signs approvals; acknowledges alarms.
  supervisor @2;
  # An operator who may also revoke leases.
  admin @3;
  mes @4;
  # The machine role of the plant MES: may ask, never sign.
}

struct Session {
  # A logged-in person, as the identity service vouches for it.
  username @0 :Text;
  roles @1 :List(Role);
  # Read from the store at every check, so a role change applies at once.
  token @2 :Text;
  # Opaque; the web keeps it in an HttpOnly cookie. Only its hash is stored.
  expiresAtNs @3 :Int64;
  # Wall-clock ns: the earlier of the inactivity and the absolute expiry.
}

struct LoginResult {
  ok @0 :Bool;
  reason @1 :Text;
  # Generic to the person (`wrong user name or password`), precise in the ledger.
  session @2 :Session;
  # Set only when ok.
}

interface Identity {
  # Holding this cap grants authority to log people in with their own credentials and to check
  # sessions; it grants no access to password hashes, no user management and no way to mint a
  # session without a credential.
  login @0 (username :Text, password :Text, terminal :Text) -> (result :LoginResult);
  check @1 (token :Text) -> (valid :Bool, session :Session);
  # Also refreshes the inactivity timer.
  logout @2 (token :Text) -> ();
  # Idempotent.
}
