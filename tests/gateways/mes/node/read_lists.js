// Read variables whole with node-opcua's OPCUAClient on its default transport settings (no
// transportSettings given: maxMessageSize and maxChunkCount 0, 640 KiB buffers in its Hello),
// over Basic256Sha256 SignAndEncrypt with its own (self-made) certificate, as the user
// OPCUA_USER with OPCUA_PASSWORD. Usage: node read_lists.js <endpoint> <nodeId>...
// Prints one JSON line per node: {"nodeId", "status", "count"} and exits 0, or {"error"}, 1.
"use strict";
const {
    OPCUAClient,
    MessageSecurityMode,
    SecurityPolicy,
    AttributeIds,
    UserTokenType,
} = require("node-opcua-client");

async function main() {
    const [endpoint, ...nodeIds] = process.argv.slice(2);
    const client = OPCUAClient.create({
        applicationName: "cell tests node-opcua client",
        endpointMustExist: false,
        securityMode: MessageSecurityMode.SignAndEncrypt,
        securityPolicy: SecurityPolicy.Basic256Sha256,
        connectionStrategy: { maxRetry: 1, initialDelay: 200, maxDelay: 500 },
    });
    await client.connect(endpoint);
    const session = await client.createSession({
        type: UserTokenType.UserName,
        userName: process.env.OPCUA_USER,
        password: process.env.OPCUA_PASSWORD,
    });
    try {
        for (const nodeId of nodeIds) {
            const value = await session.read({ nodeId, attributeId: AttributeIds.Value });
            console.log(JSON.stringify({
                nodeId,
                status: value.statusCode.name,
                count: value.value && value.value.value ? value.value.value.length : null,
            }));
        }
    } finally {
        await session.close();
        await client.disconnect();
    }
}

main().then(() => process.exit(0), (err) => {
    console.log(JSON.stringify({ error: String(err && err.message || err) }));
    process.exit(1);
});
