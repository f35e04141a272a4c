// Bearer tokens in the browser pages. A map server with tokens is opened as
// /#access_token=TOKEN or /maps/{map}/view#access_token=TOKEN (a fragment never reaches
// the server or its logs); the token is kept for this tab and sent as the `access_token`
// query parameter, which event streams and the glTF loader can carry (they cannot set an
// Authorization header). Without a token, or with one the server does not know or that
// does not grant the map, the page says so and offers a box to paste one into.

const storageKey = 'terrainmesh_access_token';
export const token = new URLSearchParams(location.hash.slice(1)).get('access_token')
  || sessionStorage.getItem(storageKey);
if (token) sessionStorage.setItem(storageKey, token);

/** `url` with this tab's token, if any. */
export const authed = (url) => token ? `${url}${url.includes('?') ? '&' : '?'}access_token=${encodeURIComponent(token)}` : url;

/**
 * Shows why the server refused (`status` 401 or 403) and the token box, inserted at the top
 * of `parent`; `document.body.dataset.auth` becomes `unauthorized` or `forbidden`.
 */
export function showTokenBox(status, parent, what = 'this page') {
  let box = document.getElementById('auth');
  if (!box) {
    box = document.createElement('form');
    box.id = 'auth';
    box.style.cssText = 'margin: 6px 0; padding: 6px 8px; border: 1px solid #b42318; border-radius: 4px; background: #fff4f2;';
    const why = document.createElement('div');
    why.id = 'auth-why';
    why.style.color = '#b42318';
    const input = document.createElement('input');
    input.id = 'auth-token';
    input.type = 'password';
    input.autocomplete = 'off';
    input.placeholder = 'access token';
    input.size = 36;
    const button = document.createElement('button');
    button.type = 'submit';
    button.textContent = 'use token';
    box.append(why, input, ' ', button);
    box.addEventListener('submit', (e) => {
      e.preventDefault();
      const t = input.value.trim();
      if (!t) return;
      sessionStorage.setItem(storageKey, t);
      location.hash = `access_token=${encodeURIComponent(t)}`;
      location.reload();
    });
    parent.prepend(box);
  }
  const text = status === 403
    ? `forbidden: this token does not grant ${what}; paste another token`
    : token
      ? 'unauthorized: the map server does not know this token; paste another, or open the page with #access_token=… in the address'
      : 'unauthorized: this map server needs a token; add #access_token=… to the address, or paste it here';
  document.getElementById('auth-why').textContent = text;
  document.body.dataset.auth = status === 403 ? 'forbidden' : 'unauthorized';
  document.body.dataset.authMessage = text;
}
