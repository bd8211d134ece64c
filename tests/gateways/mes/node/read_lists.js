// Read variables whole with node-opcua's OPCUAClient on its default transport settings (no
// transportSettings given: maxMessageSize and maxChunkCount 0, 640 KiB buffers in its Hello).
// Usage: node read_lists.js <endpoint> <nodeId>...  Prints one JSON line per node:
// {"nodeId", "status", "count", "firstIds"} and exits 0, or prints {"error"} and exits 1.
"use strict";
const { OPCUAClient, MessageSecurityMode, SecurityPolicy, AttributeIds } = require("node-opcua-client");

async function main() {
    const [endpoint, ...nodeIds] = process.argv.slice(2);
    const client = OPCUAClient.create({
        endpointMustExist: false,
        securityMode: MessageSecurityMode.None,
        securityPolicy: SecurityPolicy.None,
        connectionStrategy: { maxRetry: 1, initialDelay: 200, maxDelay: 500 },
    });
    await client.connect(endpoint);
    const session = await client.createSession();
    try {
        for (const nodeId of nodeIds) {
            const value = await session.read({ nodeId, attributeId: AttributeIds.Value });
            const items = value.value && Array.isArray(value.value.value) ? value.value.value : [];
            const ids = items.slice(0, 3).map((item) => {
                const order = item && (item.jobOrder || item.JobOrder);
                return order ? order.jobOrderID || order.JobOrderID || null : item && (item.jobOrderID || null);
            });
            console.log(JSON.stringify({
                nodeId,
                status: value.statusCode.name,
                count: value.value && value.value.value ? value.value.value.length : null,
                firstIds: ids,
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
