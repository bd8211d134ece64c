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
  retryAfterS @3 :UInt32;
  # Set when a failed-login limit refused the attempt before any password was checked: the
  # seconds until the login's source may try again (it says nothing about the account).
}

interface Identity {
  # Holding this cap grants authority to log people in with their own credentials and to check
  # sessions; it grants no access to password hashes, no user management and no way to mint a
  # session without a credential.
  login @0 (username :Text, password :Text, terminal :Text, source :Text)
      -> (result :LoginResult);
  # `source` is where the attempt came from, as the relaying service saw it: `http:<address>`
  # from the console, `opcua:<client certificate thumbprint, 16 hex digits>@<address>` (or
  # `opcua:<address>` without a certificate) from the MES gateway. Failed logins are counted and
  # locked per source, never per user name, so a flood from one source never locks the account
  # for another; an empty source is counted under the terminal.
  check @1 (token :Text, touch :Bool = true) -> (valid :Bool, session :Session);
  # With `touch` (the default, so older callers keep it) the check also refreshes the inactivity
  # timer; without, it only reads, so a page left open on a live stream does not keep a session
  # alive forever.
  logout @2 (token :Text) -> ();
  # Idempotent.
  accountRoles @3 (username :Text) -> (roles :List(Role));
  # The roles of an enabled account; empty for an unknown or disabled one. For re-checking a
  # long-lived protocol session opened with the account's password (an OPC UA session), which
  # must end when the account is disabled or loses its roles. Says no more than a login would.
}

struct UserRecord {
  # A user as an administrator sees it; never the password or its hash.
  username @0 :Text;
  roles @1 :List(Role);
  disabled @2 :Bool;
  # A disabled user cannot log in and has no sessions.
  createdAtNs @3 :Int64;
  updatedAtNs @4 :Int64;
  # Wall-clock ns of the last change to the account (password, roles, enabled or disabled).
}

enum AdminRefusal {
  # Why a user-management call was not carried out.
  none @0;
  notLoggedIn @1;
  # The admin token is not a valid session (forged, expired, ended).
  notAdmin @2;
  # The session is valid but does not have the admin role.
  unknownUser @3;
  userExists @4;
  invalid @5;
  # A user name, role list or password breaks the rules; `field` names which.
  selfLockout @6;
  # An admin may not disable themselves or take away their own admin role.
  lastAdmin @7;
  # The last enabled admin may not be disabled or lose the admin role.
}

struct AdminResult {
  # The answer to every UserAdmin call: done, or refused with a typed reason.
  done @0 :Bool;
  refusal @1 :AdminRefusal;
  reason @2 :Text;
  # One sentence for the person; never a password.
  field @3 :Text;
  # With `invalid`: `username`, `roles` or `password`.
  user @4 :UserRecord;
  # The user as it stands after the change; set when done (not by `list`).
  sessionsEnded @5 :UInt32;
  # How many of the user's sessions the change ended (disable, password reset).
}

interface UserAdmin {
  # Holding this cap grants authority to relay an administrator's user management: every call
  # carries the admin's own session token, which the identity service verifies (valid, role
  # admin) itself, so the holder can do nothing an admin's session would not. It grants no access
  # to password hashes, no way to log in as anyone and no way to mint a session. Every change and
  # every refusal goes to the audit ledger with the admin as the person.
  list @0 (adminToken :Text) -> (result :AdminResult, users :List(UserRecord));
  # Every user, by name.
  add @1 (adminToken :Text, username :Text, roles :List(Role), password :Text)
      -> (result :AdminResult);
  # A new enabled user with an initial password (checked against the password rules).
  resetPassword @2 (adminToken :Text, username :Text, password :Text) -> (result :AdminResult);
  # A new password; the user's sessions end.
  disable @3 (adminToken :Text, username :Text) -> (result :AdminResult);
  # The user can no longer log in; their sessions end. Not oneself, not the last admin.
  enable @4 (adminToken :Text, username :Text) -> (result :AdminResult);
  # The user may log in again.
  setRoles @5 (adminToken :Text, username :Text, roles :List(Role)) -> (result :AdminResult);
  # Replace the user's roles; applies to their open sessions at their next check. An admin
  # keeps their own admin role, and the last enabled admin keeps theirs.
}

interface CertificateSessions {
  # Holding this cap grants authority to open an identity session for an X.509 user whose
  # certificate the holder verified itself (only the OPC UA gateway sees the user token's
  # signature over its secure channel, so no other service could check it). The identity
  # service bounds what the holder can vouch for: never a name that is an account of the
  # identity store (so never an operator, supervisor or admin), never a role beyond `mes` or
  # `viewer`, and the session ends like any other (logout, expiry). Only gateways.mes holds it.
  open @0 (name :Text, role :Role, thumbprint :Text, terminal :Text) -> (result :LoginResult);
  # A session for the certificate user `name`; refused (ok=false, with the reason) otherwise.
}
