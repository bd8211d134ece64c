@0xdae80d5c268c4aa8;
# Types shared by every interface of the cell supervisor.

struct Actor {
  # Who issues a request: the service that relays it and the person behind it, if any.
  service @0 :Text;
  # The service name as the launcher knows it (`web`, `gateways.mes`, `jobs`, ...).
  person @1 :Text;
  # The authenticated user name, or empty when no person is involved.
  terminal @2 :Text;
  # Where the person sat (a console session id, an OPC UA session, `cli`); empty if none.
  session @3 :Text;
  # The identity session the person acts under (a console login, the identity session opened
  # when an OPC UA user was verified). The service that acts resolves `person` and the roles from
  # it with the identity service itself; a name the caller writes in `person` is not believed.
  # Never logged or stored. The service itself is never taken from `service`: it is the holder
  # the capability was minted for, and a call naming another is refused and ledgered.
}

interface Subscription {
  # Holding this cap keeps a subscription alive; it grants nothing else. Dropping the cap or
  # calling cancel ends the subscription.
  cancel @0 () -> ();
  # Stop the pushes now. Idempotent.
}
